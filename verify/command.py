"""``shieldkit verify PATH [--method exhaustive|z3|both|storm] [--json FILE] [--report DIR]``.

PATH is a run directory (its ``shield.safetensors``), a learned shield file, or a table shield
file. Gridworld shields are checked on every state (exhaustively, with z3, or both) for
(1) no allowed unsafe joint action, (2) nonempty allowed sets and (3) liveness; Overcooked
shields get a sampled audit (statistical, not a proof). Exit code: 0 when every property
holds (and the methods agree), 1 when one fails (or exhaustive and z3 disagree), 2 for bad
input (a ShieldkitError, which the CLI prints as one line). A certified gridworld shield gets
a ``certificate.json`` beside it; ``--certificate CERT`` re-checks one.

Programmatic use (what the CLI does)::

    from shieldkit.verify.command import load_for_verify, verify_shield
    from shieldkit.verify.report import write_report

    result = verify_shield(load_for_verify("runs/demo/run"), "both")
    result.write_json("verification.json")
    write_report(result, "report/")
    code = 0 if result.holds else 1
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from shieldkit.contract import (
    DEFAULT_CHUNK_SIZE,
    DEFAULT_CONFIGURATIONS,
    DEFAULT_EPISODES,
    DEFAULT_MAX_STATES,
    DEFAULT_MAX_VIOLATIONS,
    EXIT_OK,
    EXIT_VIOLATION,
)
from shieldkit.envs.spec import ENV_SPECS
from shieldkit.errors import ShieldFileError, ShieldkitError
from shieldkit.run_dir import CONFIG_FILE, read_config
from shieldkit.shield_io import load_shield
from shieldkit.shield_meta import Shield
from shieldkit.verify.evaluation import check_shield_fits, shield_layout
from shieldkit.verify.results import (
    VerificationResult,
    by_state,
    coordinates,
    describe_joint_action,
    verdict,
)
from shieldkit.verify.streaming import StreamOptions

if TYPE_CHECKING:
    from shieldkit.verify.sampled import Policy

METHODS = ("exhaustive", "z3", "both", "storm")
"""Methods for gridworld shields (every state); ``storm`` checks with the exhaustive engine
and the Storm model checker (optional: stormpy) and compares them (``verify.storm``)."""

OVERCOOKED_METHODS = ("sampled", "position", "ibp")
"""Methods for Overcooked shields: the rollout audit, the position-complete audit (every
reachable chef placement, with bound propagation too), bound propagation alone."""

LOCAL_METHODS = ("compositional",)
"""Methods for local-view shields beside those of gridworld shields (with ``--agents K``)."""

ALL_METHODS = (*METHODS, *OVERCOOKED_METHODS, *LOCAL_METHODS)
"""Values of ``--method`` (default: ``exhaustive`` for gridworld, ``sampled`` for Overcooked,
``compositional`` for a local-view shield without ``--agents``)."""


def _check_run_config(run_dir: Path, shield: Shield) -> None:
    """ShieldFileError when the run's config.json names another env, layout or agent count."""
    cfg = read_config(run_dir)
    if cfg is None:
        return
    meta = shield.meta
    problems = []
    if cfg.get("env") not in (None, meta.env_id):
        problems.append(f"env {cfg['env']!r} but the shield is for {meta.env_id!r}")
    if cfg.get("agents") not in (None, meta.agents):
        problems.append(f"{cfg['agents']} agents but the shield has {meta.agents}")
    if cfg.get("layout") not in (None, meta.layout):
        problems.append(f"layout {cfg['layout']!r} but the shield is for {meta.layout!r}")
    if problems:
        raise ShieldFileError(f"{run_dir}: the run's config.json says {problems[0]}")


def load_for_verify(path: str | Path, runtime: str | None = None) -> Shield:
    """Load the shield at ``path`` (run dir, .safetensors, table JSON, or an exported artifact
    directory, evaluated by ``runtime``: numpy or onnx, None for the artifact's own) and check
    it is sane."""
    p = Path(path)
    if not p.exists():
        raise ShieldFileError(f"no such shield file or run directory: {p}")
    from shieldkit.export import artifact_shield, is_artifact_dir

    if is_artifact_dir(p):
        return artifact_shield(p, runtime)
    if runtime is not None:
        raise ShieldkitError(
            "--runtime is for an exported artifact directory (shieldkit export); a shield "
            "file or run directory is evaluated by torch"
        )
    shield = load_shield(p)
    if p.is_dir():
        _check_run_config(p, shield)
    from shieldkit.local_shield import LocalShield

    if isinstance(shield, LocalShield):
        return shield  # it reads any K on any map: the map and K come with the check
    # What the file says about its environment is input too: a problem names the file.
    env = shield.meta.env_id
    spec = ENV_SPECS.get(env)
    if spec is None or spec.verify_method == "compositional":
        raise ShieldFileError(f"{p}: cannot verify a shield for environment {env!r}")
    if env == "gridworld":
        try:
            check_shield_fits(shield, shield_layout(shield))
        except ShieldkitError as exc:
            raise ShieldFileError(f"{p}: {exc}") from None
    return shield


def verified_file(path: str | Path) -> Path:
    """The file a certificate of ``path`` binds: an artifact directory's manifest (which binds
    every artifact file by SHA-256), else the shield file."""
    from shieldkit.export import is_artifact_dir
    from shieldkit.runtime import MANIFEST_FILENAME
    from shieldkit.verify.certificate import shield_file

    return Path(path) / MANIFEST_FILENAME if is_artifact_dir(path) else shield_file(path)


def _rollout_policy(path: str | Path, shield: Shield, seed: int) -> Policy:
    """The policy at ``path`` under ``shield``, after checking that it fits the shield."""
    from shieldkit.policy_io import load_policy, shielded_sampler

    policy, meta = load_policy(path)
    smeta = shield.meta
    mismatch = [
        f"{name} {mine!r} vs the shield's {theirs!r}"
        for name, mine, theirs in (
            ("env", meta.get("env_id"), smeta.env_id),
            ("layout", meta.get("layout"), smeta.layout),
            ("agents", policy.agents, smeta.agents),
            ("obs_dim", policy.obs_dim, smeta.obs_dim),
            ("actions", policy.num_actions, smeta.num_actions),
        )
        if mine != theirs
    ]
    if mismatch:
        raise ShieldkitError(f"policy {path} does not fit the shield: {', '.join(mismatch)}")
    return shielded_sampler(policy, shield, seed)


def verify_shield(
    shield: Shield,
    method: str | None = "exhaustive",
    *,
    episodes: int | None = None,
    seed: int = 0,
    z3_query: str = "auto",
    policy: str | Path | None = None,
    stream: StreamOptions | None = None,
    configurations: int = DEFAULT_CONFIGURATIONS,
) -> VerificationResult:
    """Verify any shield: gridworld -> exhaustive / z3 / both, Overcooked -> sampled /
    position / ibp (``method`` None: ``exhaustive`` or ``sampled``, by the shield's env).

    ``stream``: how the exhaustive check streams over the states (chunk size, listed
    entries, work directory, backend; ``verify.streaming.StreamOptions``); its listed entries
    and JSON-lines file apply to every method (None: every entry listed, no file). ``policy``: a
    trained policy file or run directory whose actor, restricted to the shield's allowed
    sets, chooses the rollout actions of the Overcooked audits (None: random actions); a
    gridworld check enumerates every state and takes no policy. ``configurations``: object
    configurations per chef placement in the position-complete audit. ``episodes``: rollout
    episodes of the Overcooked audits (None: ``DEFAULT_EPISODES``); a gridworld check refuses
    it."""
    env = shield.meta.env_id
    if method is None:
        spec = ENV_SPECS.get(env)
        method = spec.verify_method if spec is not None else "exhaustive"
    if method not in ALL_METHODS:
        raise ShieldkitError(f"unknown method {method!r}: use one of {', '.join(ALL_METHODS)}")
    if env == "overcooked":
        if method in METHODS:
            raise ShieldkitError(
                f"--method {method} needs a finite gridworld (it enumerates every state); "
                "Overcooked shields get a sampled audit (--method sampled, the default), a "
                "position-complete audit (--method position) or bound propagation (--method ibp)"
            )
        rollout = None if policy is None else _rollout_policy(policy, shield, seed)
        name = None if policy is None else str(policy)
        episodes = DEFAULT_EPISODES if episodes is None else episodes
        if method == "sampled":
            from shieldkit.verify.sampled import verify_sampled

            sampled = verify_sampled(
                shield, episodes=episodes, seed=seed, policy=rollout, policy_name=name
            )
            return _listed(sampled, stream)
        from shieldkit.verify.positions import verify_positions

        audited = verify_positions(
            shield,
            episodes=episodes,
            configurations=configurations,
            seed=seed,
            policy=rollout,
            policy_name=name,
            audit=method == "position",
        )
        return _listed(audited, stream)
    if env != "gridworld":
        raise ShieldkitError(f"cannot verify a shield for environment {env!r}")
    if method in OVERCOOKED_METHODS:
        raise ShieldkitError(
            f"--method {method} is for Overcooked shields; a gridworld shield is checked on "
            "every state (use exhaustive, z3 or both)"
        )
    if policy is not None:
        raise ShieldkitError(
            "--policy is for the sampled audit of Overcooked shields; a gridworld check "
            "enumerates every state and needs no rollouts"
        )
    if episodes is not None:
        raise ShieldkitError(
            "--episodes is for the rollout audits of Overcooked shields; a gridworld check "
            "enumerates every state and needs no rollouts"
        )
    from shieldkit.verify.evaluation import evaluate_shield
    from shieldkit.verify.exhaustive import verify_exhaustive

    if method == "exhaustive":
        opts = stream or StreamOptions()
        if opts.backend == "ray":
            from shieldkit.verify.distributed import ray_runner
            from shieldkit.verify.streaming import verify_streaming

            return verify_streaming(shield, opts, runner=ray_runner(opts.address))
        return verify_exhaustive(shield, options=opts)
    if method == "storm":
        from shieldkit.verify.storm import import_stormpy

        import_stormpy()  # before any state is evaluated: a missing extra is one line
    from shieldkit.verify.cost import check_feasible
    from shieldkit.verify.evaluation import check_shield_fits, shield_layout

    # z3, both and storm evaluate every state at once: refuse what cannot fit before enumerating.
    layout = shield_layout(shield)
    check_shield_fits(shield, layout)
    limit = None if stream is None else stream.max_states
    check_feasible(
        layout,
        shield.meta.agents,
        max_states=DEFAULT_MAX_STATES if limit is None else limit,
        in_memory=True,
        method=method,
    )
    evaluation = evaluate_shield(shield, layout)
    from shieldkit.verify import smt

    if method == "storm":
        from shieldkit.verify.storm import verify_storm

        return _listed(verify_storm(shield, evaluation), stream)
    if method == "z3":
        return _listed(smt.verify_z3(shield, evaluation=evaluation, query=z3_query), stream)
    return _listed(smt.verify_both(shield, evaluation=evaluation, query=z3_query), stream)


def _listed(result: VerificationResult, stream: StreamOptions | None) -> VerificationResult:
    """Apply ``--all-violations`` and ``--max-violations`` to a check that collected every
    entry (the Overcooked audits, z3): write every violation as JSON lines, then keep the
    first ``max_listed`` entries of each list, with exact counts. None: everything, as is."""
    if stream is None:
        return result
    if stream.all_violations is not None:
        from shieldkit.fileio import atomic_write_text

        target = Path(stream.all_violations)
        target.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(
            target, "".join(json.dumps(v.to_json()) + "\n" for v in result.violations)
        )
    if stream.max_listed is None:
        return result
    return result.listing_first(stream.max_listed)


def _violation_lines(result: VerificationResult, limit: int = 10) -> list[str]:
    """One line per violating state (its first violation), with the count of the others."""
    groups = by_state(result.violations)
    lines = []
    for items in groups[:limit]:
        v = items[0]
        positions = v.positions
        more = f" (+{len(items) - 1} more here)" if len(items) > 1 else ""
        lines.append(
            f"    {list(map(list, positions))}: {describe_joint_action(result.env, v.joint_action)}"
            f" -> {v.kind}{more}"
        )
    rest = result.violating_states - min(limit, len(groups))
    if rest > 0:
        lines.append(f"    ... and {rest:,} more states (see --json / --report / --all-violations)")
    return lines


def _plural(n: int, word: str) -> str:
    return f"{n:,} {word}" if n == 1 else f"{n:,} {word}s"


def verification_lines(result: VerificationResult) -> list[str]:
    """A short human-readable summary of a result (what ``shieldkit verify`` prints)."""
    coords = coordinates(result.env)
    lines = [
        f"shield      {result.env} / {result.layout} / K={result.agents}, method {result.method}",
        f"states      {result.states_checked:,} checked, {result.joint_actions_checked:,} joint "
        f"actions classified, {result.seconds:.2f} s",
    ]
    if result.constraint1_holds:
        c1 = "holds"
    else:
        what = "joint action" if result.agents == 2 else "agent pair"
        c1 = (
            f"VIOLATED: {_plural(result.violations_total, 'allowed unsafe ' + what)} in "
            f"{_plural(result.violating_states, 'state')}"
        )
        kinds = result.kind_counts
        c1 += f" ({kinds.get('same_cell', 0):,} same_cell, {kinds.get('swap', 0):,} swap)"
    lines.append(f"(1) no allowed unsafe joint action:      {c1}")
    if not result.constraint1_holds:
        lines.append(f"    positions {coords} of agent 0, 1, ...: the allowed joint action -> kind")
        lines += _violation_lines(result)
    c2 = (
        "holds"
        if result.constraint2_holds
        else f"VIOLATED: {_plural(result.empty_total, 'empty set')}"
    )
    lines.append(f"(2) every allowed set nonempty:          {c2}")
    if result.liveness is not None:
        live = result.liveness
        if live.holds:
            c3 = f"holds (the goal is reachable from {live.live_states:,} states)"
        else:
            c3 = f"VIOLATED: {_plural(live.deadlocked_total, 'state')} deadlocked by the shield"
        if live.map_deadlocked_total:
            c3 += f"; {live.map_deadlocked_total:,} deadlocked by the map itself (not counted)"
        lines.append(f"(3) the goal stays reachable (liveness): {c3}")
        for positions in live.deadlocked[:5]:
            lines.append(f"    {list(map(list, positions))} cannot reach the goal")
        if live.deadlocked_total > 5:
            lines.append(f"    ... and {live.deadlocked_total - 5:,} more (see --json / --report)")
        if live.memory_bytes is not None:
            lines.append(
                f"    liveness graph: implicit (per-agent tables), {live.memory_bytes / 2**20:,.1f}"
                f" MiB of distances, flags and allowed masks, {live.seconds:.1f} s"
            )
    if result.agreement is not None:
        a = result.agreement
        word = "agree" if a.agree else f"DISAGREE on {_plural(len(a.disagreements), 'state')}"
        lines.append(f"exhaustive vs {a.engine}: {word} ({a.states_compared:,} states compared)")
        for d in a.disagreements[:5]:
            lines.append(
                f"    {list(map(list, d.positions))}: {d.check} violated by exhaustive "
                f"{d.exhaustive}, by {a.engine} {d.z3}"
            )
        if len(a.disagreements) > 5:
            lines.append(f"    ... and {len(a.disagreements) - 5:,} more (see --json)")
        if a.engine == "storm":
            from shieldkit.verify.storm import storm_lines

            lines += storm_lines(result)
    bound = ""
    if result.most_permissive_count is not None:
        bound = (
            f"; the most permissive certified decentralized shield must block "
            f"{result.most_permissive_count:,} ({result.most_permissive_fraction:.1%})"
        )
    lines.append(
        f"blocked     {result.conservativeness_count:,} safe joint actions "
        f"({result.conservativeness_fraction:.1%}){bound}"
    )
    if result.margin is not None:
        lines.append(f"margin      min |F_i - t| = {result.margin:.3g}")
    if result.numerics is not None:
        lines += numerics_lines(result)
    if result.sampled is not None:
        s = result.sampled
        bound = (
            f"; 95% upper bound on the violation rate {s.violation_rate_upper_bound:.3g}"
            if s.violation_rate_upper_bound is not None
            else ""
        )
        lines.append(
            f"sampled     {s.episodes} episodes, {s.visited_states:,} visited states{bound}"
        )
        lines.append(f"rollouts    {s.rollout_policy}")
        lines.append(f"            ({s.note})")
    if result.position_audit is not None:
        lines += position_lines(result.position_audit)
    if result.truncated:
        lines.append(
            "listed      the JSON and report list the first entries of each list "
            "(--max-violations); the counts above are exact"
        )
    chunks = result.extra.get("chunks")
    if chunks and chunks > 1:
        lines.append(
            f"streamed    {chunks:,} chunks of {result.extra.get('chunk_size', 0):,} states "
            f"({result.extra.get('resumed_chunks', 0):,} resumed), backend "
            f"{result.extra.get('backend', 'local')}"
        )
    lines.append(f"verdict     {verdict(result)}")
    return lines


def numerics_lines(result: VerificationResult) -> list[str]:
    """Summary lines of the float error bounds against the margin (``verify.numerics``)."""
    num = result.numerics
    if num is None:
        return []
    if not num.modelled:
        return ["float error  not modelled for this shield type (taken as 0)"]
    slack = "n/a" if num.min_slack is None else f"{num.min_slack:.3g}"
    lines = [
        f"float error  bound <= {num.float_error_bound:.3g} on every entry (any float32 "
        f"evaluation); min (|F_i - t| - bound_i) = {slack}"
    ]
    if not num.holds:
        at = num.slack_at
        where = (
            ""
            if at is None
            else (
                f"; e.g. {list(map(list, at.positions))} agent {at.agent} action {at.action}: "
                f"F_i = {at.safety:.9g}, bound {at.bound:.3g}"
            )
        )
        lines.append(
            f"             VIOLATED: {num.within_error:,} decisions within floating-point error "
            f"of the threshold{where}"
        )
    return lines


def position_lines(audit: dict[str, Any]) -> list[str]:
    """Summary lines of an Overcooked position-complete audit / bound propagation."""
    lines = []
    pos = audit.get("audit")
    if pos is not None:
        lines.append(
            f"placements  {pos['pose_pairs']:,} reachable (positions, orientations) of the two "
            f"chefs x {pos['configurations']:,} object configurations from visited states"
        )
        lines.append(
            f"            {pos['violating_pose_pairs']:,} placements with an allowed collision; "
            f"{pos['unvisited_pose_pairs']:,} never visited by the rollouts"
        )
    ibp = audit.get("ibp")
    if ibp is not None:
        lines.append(
            f"bounds      {ibp['certified']:,} of {ibp['total']:,} (placement, colliding joint "
            f"action) certified blocked for every object configuration "
            f"({ibp['fraction']:.1%}; {ibp['note']})"
        )
    return lines


def stream_options(args: argparse.Namespace, path: str | Path) -> StreamOptions:
    """The ``StreamOptions`` of the verify flags."""
    from shieldkit.verify.certificate import sha256_file

    work = getattr(args, "work_dir", None)
    sha = None
    if work:
        file = verified_file(path)
        sha = sha256_file(file) if file.is_file() else None
    limit = getattr(args, "max_violations", DEFAULT_MAX_VIOLATIONS)
    every = getattr(args, "all_violations", None)
    return StreamOptions(
        chunk_size=DEFAULT_CHUNK_SIZE
        if getattr(args, "chunk_size", None) is None
        else int(args.chunk_size),
        max_listed=None if limit is None or limit < 0 else int(limit),
        all_violations=None if not every else Path(every),
        work_dir=None if not work else Path(work),
        progress=not getattr(args, "no_progress", False) and sys.stderr.isatty(),
        backend=str(getattr(args, "backend", None) or "local"),
        address=getattr(args, "address", None),
        shield_sha256=sha,
        max_states=getattr(args, "max_states", None),
    )


def exit_code(result: VerificationResult) -> int:
    """0 when the result holds; 1 for a violation, a deadlock or a disagreement of two engines."""
    return EXIT_OK if result.holds else EXIT_VIOLATION


def _recheck_certificate(args: argparse.Namespace) -> int:
    """``verify SHIELD --certificate CERT``: the hash first, then a fresh verification under
    the certificate's stated conditions, re-derived into a certificate and compared field
    by field (``verify.certificate``)."""
    from shieldkit.verify import certificate as cert_mod

    source = str(args.certificate)
    cert = cert_mod.load_certificate(source)
    # Before the file is parsed: any changed byte is "does not match" (exit 1), even one
    # that leaves the file unloadable. A missing file is left to load_for_verify (exit 2).
    if verified_file(args.path).is_file():
        mismatch = cert_mod.hash_mismatch(cert, verified_file(args.path))
        if mismatch:
            sys.stderr.write(f"shieldkit: {mismatch}\n")
            return EXIT_VIOLATION
    shield = load_for_verify(args.path, getattr(args, "runtime", None))
    from shieldkit.local_shield import LocalShield

    if cert.get("scope") == cert_mod.SCOPE_ANY_K:
        from shieldkit.verify.local_command import recheck_local_certificate

        return recheck_local_certificate(args, cert, shield)
    if isinstance(shield, LocalShield):
        from shieldkit.verify.compositional import bind_for_certificate

        shield = bind_for_certificate(shield, cert)
    method = cert_mod.certificate_method(cert)
    z3_query = str(getattr(args, "z3_query", None) or "auto")
    stated = cert_mod.stated_shield(cert, shield)
    try:
        result = verify_shield(stated, method, z3_query=z3_query)
    except ShieldkitError:
        if stated.meta == shield.meta:
            raise
        # The shield cannot be evaluated as the certificate states (another K, a layout
        # that does not parse or fit): the stated conditions differ from the file's, which
        # the re-derivation under the file's own conditions names.
        result = verify_shield(shield, method, z3_query=z3_query)
    print("\n".join(verification_lines(result)))
    problems, note = cert_mod.recheck_problems(
        cert, shield, verified_file(args.path), result, source
    )
    if note:
        print(note)
    if problems:
        more = ""
        if len(problems) > 1:
            fields = [line.split(":")[0] for line in problems[1:]]
            shown = ", ".join(fields[:6]) + (", ..." if len(fields) > 6 else "")
            more = f" (and {len(fields)} more: {shown})"
        sys.stderr.write(f"shieldkit: certificate {source} does not hold: {problems[0]}{more}\n")
        return EXIT_VIOLATION
    print(f"certificate {source} re-checked: every field matches a fresh verification")
    return EXIT_OK


def input_run_dirs(path: str | Path) -> list[tuple[str, Path]]:
    """The run directory a command reads with the shield at ``path``: ``path`` itself, or the
    folder of a shield file that holds a run's ``config.json``; for ``fileio.check_outputs``."""
    p = Path(path)
    if p.is_dir():
        return [("the input run directory", p)]
    if (p.parent / CONFIG_FILE).is_file():
        return [("the run directory of the input shield", p.parent)]
    return []


def check_verify_outputs(args: argparse.Namespace, stream: StreamOptions) -> None:
    """ShieldkitError (one line) when an output of ``verify`` would overwrite an input: the
    shield, the policy, a file of the run directory or of the work directory."""
    from shieldkit.fileio import check_outputs
    from shieldkit.verify.certificate import default_certificate_path

    certificate = default_certificate_path(verified_file(args.path))
    policy = getattr(args, "policy", None)
    work = [] if stream.work_dir is None else [("the work directory", stream.work_dir)]
    check_outputs(
        outputs=[
            ("--json", getattr(args, "json", None)),
            ("--all-violations", stream.all_violations),
            ("--report", getattr(args, "report", None)),
            ("--certificate-out", getattr(args, "certificate_out", None) or certificate),
        ],
        inputs=[
            ("the input shield", verified_file(args.path)),
            ("the policy", policy),
        ],
        input_dirs=[*input_run_dirs(args.path), *work],
        may_replace=[certificate],
    )


def run_verify_command(args: argparse.Namespace) -> int:
    """CLI handler of ``shieldkit verify``."""
    from shieldkit.local_shield import LocalShield

    if getattr(args, "certificate", None):
        return _recheck_certificate(args)
    method = getattr(args, "method", None)
    shield = load_for_verify(args.path, getattr(args, "runtime", None))
    if isinstance(shield, LocalShield):
        from shieldkit.verify.compositional import layout_for
        from shieldkit.verify.fleet_audit import AUDIT_FLAGS
        from shieldkit.verify.local_command import run_local_verify

        agents = getattr(args, "agents", None)
        audit = any(getattr(args, f, None) is not None for f in AUDIT_FLAGS)
        if agents is None or method == "compositional" or audit:
            return run_local_verify(args, shield)
        # --agents K: every state of K agents, through the adapter that presents it as a
        # K-agent shield; the certificate's scope is then "K agents on this map".
        shield = shield.bind(layout_for(shield, getattr(args, "layout", None)), int(agents))
    elif method == "compositional":
        raise ShieldkitError("--method compositional is for local-view shields")
    else:
        from shieldkit.verify.fleet_audit import AUDIT_FLAGS

        for flag in ("layout", "agents", *AUDIT_FLAGS):
            if getattr(args, flag, None) is not None:
                raise ShieldkitError(
                    f"--{flag.replace('_', '-')} is for local-view shields; this shield "
                    "records its own map and K"
                )
    stream = stream_options(args, args.path)
    check_verify_outputs(args, stream)
    if stream.backend not in ("local", "ray"):
        raise ShieldkitError(f"unknown backend {stream.backend!r}: use local or ray")
    if stream.address and stream.backend != "ray":
        raise ShieldkitError("--address is for --backend ray")
    if stream.chunk_size <= 0:
        raise ShieldkitError(
            f"--chunk-size must be a positive number of states, got {stream.chunk_size}"
        )
    if stream.backend == "ray" and (method or "exhaustive") != "exhaustive":
        raise ShieldkitError("--backend ray shards the exhaustive check (--method exhaustive)")
    if stream.backend == "ray" and stream.address:
        from shieldkit.verify.distributed import check_reachable

        check_reachable(stream.address)
    result = verify_shield(
        shield,
        method,
        episodes=getattr(args, "episodes", None),
        seed=int(getattr(args, "seed", 0)),
        z3_query=str(getattr(args, "z3_query", None) or "auto"),
        policy=getattr(args, "policy", None),
        stream=stream,
        configurations=int(getattr(args, "configurations", DEFAULT_CONFIGURATIONS)),
    )
    print("\n".join(verification_lines(result)))
    json_path: Any = getattr(args, "json", None)
    if json_path:
        result.write_json(json_path)
    report_dir: Any = getattr(args, "report", None)
    if report_dir:
        from shieldkit.verify.report import write_report

        index = write_report(result, report_dir)
        print(f"report      {index}")
    if stream.all_violations is not None:
        print(f"violations  every one in {stream.all_violations} (JSON lines)")
    if result.certified:
        from shieldkit.verify import certificate as cert_mod

        bound = verified_file(args.path)
        target = getattr(args, "certificate_out", None) or cert_mod.default_certificate_path(bound)
        certificate = cert_mod.build_certificate(result, shield, bound)
        written = cert_mod.write_certificate(certificate, target)
        print(f"certificate {written}")
    return exit_code(result)


def run_report_command(args: argparse.Namespace) -> int:
    """``shieldkit report RUN_DIR... --out DIR``: verify each run, add its learning curves.

    Exit 0 when every run's shield is certified, 1 when any verification found a violation or
    a deadlock (the report is written either way).
    """
    from shieldkit.fileio import check_outputs
    from shieldkit.run_dir import METRICS_FILE, read_metrics
    from shieldkit.verify.report import RunSection, write_sections

    for run in args.runs:
        if not Path(run).is_dir():
            raise ShieldkitError(f"not a run directory: {run}")
    check_outputs(
        outputs=[("--out", args.out)],
        input_dirs=[("the input run directory", Path(run)) for run in args.runs],
    )
    from shieldkit.local_shield import LocalShield

    sections = []
    for run in args.runs:
        path = Path(run)
        shield = load_for_verify(path)
        result: Any
        if isinstance(shield, LocalShield):
            # A local-view shield: the compositional check on the map it records (any K).
            from shieldkit.verify.compositional import layout_for, verify_compositional

            limit = getattr(args, "max_violations", DEFAULT_MAX_VIOLATIONS)
            result = verify_compositional(shield, layout_for(shield, None), max_listed=limit)
        else:
            result = verify_shield(shield, None, stream=stream_options(args, path))
        metrics_file = path / METRICS_FILE
        metrics = read_metrics(metrics_file) if metrics_file.is_file() else None
        sections.append(RunSection(path.name or str(path), result, metrics))
    index = write_sections(sections, args.out, "shieldkit training and verification report")
    held = sum(s.result.holds for s in sections)
    print(f"report written to {index}")
    anyk = sum(not isinstance(s.result, VerificationResult) for s in sections)
    note = f" ({anyk} local-view: (1) and (2) for any K)" if anyk else ""
    print(f"verdict: {held} of {len(sections)} shields pass (1), (2) and (3){note}")
    return EXIT_OK if held == len(sections) else EXIT_VIOLATION
