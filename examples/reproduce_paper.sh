#!/usr/bin/env bash
# Reproduce Figures 2 and 3 of the paper: 3 methods x 3 domains x TRIALS trials.
#
# Writes OUT (default runs/paper, in the ignored runs/ folder; relative paths are taken from
# the repository root): OUT/README.md is the report, with OUT/summary.json and the figures;
# OUT/runs/ holds the trials. Running it again resumes the trials that have not finished.
# The committed reproduction, reports/paper_v6/, is the same grid at
#   TRIALS=3 PRESET=quick STEPS=500000 examples/reproduce_paper.sh
# On a Ray cluster: BACKEND=ray ADDRESS=ray://head:10001 examples/reproduce_paper.sh
# Uses the repository's .venv (make setup), or SHIELDKIT=/path/to/shieldkit.
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$ROOT"
TRIALS=${TRIALS:-10}
PRESET=${PRESET:-paper}
BACKEND=${BACKEND:-local}
OUT=${OUT:-runs/paper}
if [ -z "${SHIELDKIT:-}" ]; then
  if [ -x .venv/bin/shieldkit ]; then
    SHIELDKIT=.venv/bin/shieldkit
  else
    SHIELDKIT=$(type -P shieldkit || true)
  fi
fi
if [ -z "$SHIELDKIT" ] || [ ! -f "$SHIELDKIT" ]; then
  echo "reproduce_paper.sh: no shieldkit command found; run 'make setup' first" >&2
  exit 2
fi
args=(experiment paper --trials "$TRIALS" --preset "$PRESET" --backend "$BACKEND" --out "$OUT")
[ -n "${STEPS:-}" ] && args+=(--steps "$STEPS")
[ -n "${ADDRESS:-}" ] && args+=(--address "$ADDRESS")
exec "$SHIELDKIT" "${args[@]}"
