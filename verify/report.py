"""Verification reports: Markdown, a self-contained HTML page, the JSON, and PNG pictures.

``write_report(result, DIR)`` (``shieldkit verify --report DIR``) writes

- ``verification.json``: the docs/design.md JSON,
- ``violations.png``: the first 50 violating states drawn on the grid, agents and an
  offending joint action (arrows; a ring for "stay"), numbered like the table's rows; every
  violation is listed in the text, one row per state,
- ``deadlocks.png``: the first 20 states the shield deadlocks (property (3)), listed too,
- ``allowed_heatmap.png``: per agent and cell, the mean number of actions the shield blocks
  for that agent when it stands there, and how many of them are safe whatever the others do,
- ``report.md`` and ``index.html`` (PNGs embedded as base64, so the page is one file).

``shieldkit report RUN_DIR... --out DIR`` (``verify.command.run_report_command``) verifies
each run's shield, adds learning curves from ``metrics.csv`` (return and unsafe actions per episode
against environment steps), and writes one page with a section per run.

A compositional check of a local-view shield (``verify.compositional``) gets a section of its
own kind: the summary, then every listed violation of (1') as local pictures (the two agents'
5x5 views and the map around the pair in its realizing state, side by side) and every listed
empty view of (2') with its picture; no PNGs (a violation is a pattern, not a state of K).

Pictures are drawn with matplotlib's Agg canvas on explicit ``Figure`` objects (no pyplot,
no global backend switch).
"""

from __future__ import annotations

import base64
import html
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from shieldkit.verify.compositional import (
    LIVENESS_NOTE,
    PICTURE_LEGEND,
    SCOPE,
    CompositionalResult,
)
from shieldkit.verify.results import (
    Positions,
    VerificationResult,
    action_names,
    by_state,
    coordinates,
    describe_joint_action,
    verdict,
)

MAX_DRAWN = 50
"""Violating states drawn in ``violations.png`` (all are listed in the text)."""

_AGENT_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b")
_ARROWS = {0: (0.0, 0.0), 1: (-1.0, 0.0), 2: (1.0, 0.0), 3: (0.0, -1.0), 4: (0.0, 1.0)}


@dataclass(frozen=True)
class RunSection:
    """One run (or one shield) of a report."""

    name: str
    """Section title (the run directory's name)."""
    result: VerificationResult | CompositionalResult
    """Its verification (of K agents, or the compositional check of a local-view shield)."""
    metrics: dict[str, np.ndarray] | None = None
    """Columns of ``metrics.csv`` (``env_steps``, ``return``, ``unsafe_actions``, ...)."""


def _figure(width: float, height: float) -> Any:
    """A matplotlib Figure on an Agg canvas."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Any, path: Path) -> Path:
    import io

    from shieldkit.fileio import atomic_write_bytes

    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    return atomic_write_bytes(path, buf.getvalue())


def _states(n: int) -> str:
    """``1 state``, ``2 states``."""
    return f"{n:,} state" if n == 1 else f"{n:,} states"


def summary_rows(result: VerificationResult) -> list[tuple[str, str]]:
    """The summary table of one result as (quantity, value) rows."""
    what = "joint actions" if result.agents == 2 else "agent pairs"
    rows = [
        ("shield", f"{result.env} / {result.layout} / K={result.agents}"),
        ("method", result.method),
        ("states checked", f"{result.states_checked:,}"),
        ("joint actions classified", f"{result.joint_actions_checked:,}"),
        (
            "(1) allowed unsafe joint actions",
            "none"
            if result.constraint1_holds
            else f"{result.violations_total:,} {what} in {_states(result.violating_states)}",
        ),
        (
            "(2) empty allowed sets",
            "none" if result.constraint2_holds else f"{result.empty_total:,}",
        ),
    ]
    if result.liveness is not None:
        live = result.liveness
        value = "none" if live.holds else _states(live.deadlocked_total)
        if live.map_deadlocked_total:
            value += f" (and {live.map_deadlocked_total:,} deadlocked by the map, not counted)"
        rows.append(("(3) states the shield deadlocks", value))
    if result.agreement is not None:
        a = result.agreement
        rows.append(
            (
                f"exhaustive vs {a.engine}",
                "agree" if a.agree else f"DISAGREE on {len(a.disagreements)} states",
            )
        )
    rows.append(
        (
            "safe joint actions blocked",
            f"{result.conservativeness_count:,} ({result.conservativeness_fraction:.1%})",
        )
    )
    if result.most_permissive_count is not None:
        rows.append(
            (
                "the most permissive certified shield blocks",
                f"{result.most_permissive_count:,} ({result.most_permissive_fraction:.1%})",
            )
        )
    rows += [
        ("margin min |F_i - t|", "n/a" if result.margin is None else f"{result.margin:.3g}"),
        (
            "float error bound (any float32 evaluation)",
            "n/a" if result.numerics is None else f"{result.numerics.float_error_bound:.3g}",
        ),
        ("time", f"{result.seconds:.2f} s"),
    ]
    if result.sampled is not None:
        smp = result.sampled
        bound = smp.violation_rate_upper_bound
        rows.append(
            ("sampled episodes / visited states", f"{smp.episodes} / {smp.visited_states:,}")
        )
        rows.append(("rollout policy", smp.rollout_policy))
        rows.append(
            (
                f"{smp.confidence:.0%} upper bound on violation rate",
                "n/a (violations found)" if bound is None else f"{bound:.3g} ({smp.note})",
            )
        )
    rows.append(("verdict", verdict(result)))
    return rows


@dataclass(frozen=True)
class _Board:
    """What a violation picture needs of a layout, in (row, col) coordinates."""

    walls: np.ndarray
    """bool ``[H, W]``: cells agents cannot stand on."""
    goals: tuple[tuple[int, int], ...]
    """Goal cells (row, col) per agent (none for Overcooked)."""
    arrows: dict[int, tuple[float, float]]
    """(d_row, d_col) of each action; actions not listed (stay, interact) get a ring."""
    row_col: bool
    """True when positions are (row, col) (gridworld), False for (x, y) (Overcooked)."""


def _board_of(result: VerificationResult) -> _Board | None:
    ev = result.extra.get("evaluation")
    if ev is not None:
        return _Board(ev.layout.walls, tuple(ev.layout.goals[: ev.agents]), _ARROWS, True)
    heat = result.extra.get("heatmap")
    if heat is not None:
        lay = heat["layout"]
        return _Board(lay.walls, tuple(lay.goals[: result.agents]), _ARROWS, True)
    kitchen = result.extra.get("overcooked_layout")
    if kitchen is not None:
        walls = np.array([[ch != " " for ch in row] for row in kitchen.terrain])
        # Overcooked actions: 0 north (y - 1), 1 south, 2 east (x + 1), 3 west; 4, 5 stay.
        moves = {0: (-1.0, 0.0), 1: (1.0, 0.0), 2: (0.0, 1.0), 3: (0.0, -1.0)}
        return _Board(walls, (), moves, False)
    return None


def _draw_grid(ax: Any, board: _Board) -> None:
    """Walls dark, floor light, goals tinted with their agent's colour."""
    from matplotlib.colors import to_rgb

    img = np.where(board.walls[..., None], 0.25, 0.95) * np.ones(3)
    for i, (r, c) in enumerate(board.goals):
        img[r, c] = 0.55 * np.array(to_rgb(_AGENT_COLORS[i % len(_AGENT_COLORS)])) + 0.45
    ax.imshow(img, interpolation="nearest")
    ax.set_xticks([])
    ax.set_yticks([])


def _legend(fig: Any, board: _Board, agents: int, arrows: bool) -> None:
    """Which colour is which agent, and what the marks mean."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles: list[Any] = [
        Line2D([], [], marker="o", ls="", color=_AGENT_COLORS[i % len(_AGENT_COLORS)],
               label=f"agent {i}")
        for i in range(agents)
    ]  # fmt: skip
    if board.goals:
        handles.append(Patch(color="#cfcfcf", label="tinted cell: that agent's goal"))
    if arrows:
        handles.append(Line2D([], [], marker=r"$\rightarrow$", ls="", color="black",
                              label="arrow: the agent's move in the joint action"))  # fmt: skip
        handles.append(Line2D([], [], marker="o", ls="", markerfacecolor="none",
                              markeredgecolor="black", label="ring: the agent stays"))  # fmt: skip
    fig.legend(handles=handles, loc="outside lower center", ncol=min(4, len(handles)), fontsize=9)


def draw_states(
    result: VerificationResult,
    path: Path,
    panels: Sequence[tuple[str, Positions, tuple[int, ...] | None]],
    title: str,
) -> Path | None:
    """A picture of states, one numbered panel each: ``(label, positions, joint action or
    None)``; a joint action is drawn as arrows (a ring for stay)."""
    board = _board_of(result)
    if board is None or not panels:
        return None
    height, width = board.walls.shape
    cols = min(5, len(panels))
    rows = (len(panels) + cols - 1) // cols
    fig = _figure(2.6 * cols, 2.7 * rows * height / max(width, 1) + 1.2)
    with_arrows = False
    for n, (label, positions, joint) in enumerate(panels):
        ax = fig.add_subplot(rows, cols, n + 1)
        _draw_grid(ax, board)
        for i, pos in enumerate(positions):
            r, c = pos if board.row_col else (pos[1], pos[0])
            ax.plot(c, r, "o", color=_AGENT_COLORS[i % len(_AGENT_COLORS)], markersize=8)
            if joint is None:
                continue
            with_arrows = True
            dr, dc = board.arrows.get(int(joint[i]), (0.0, 0.0))
            if dr == 0 and dc == 0:
                ax.plot(c, r, "o", markerfacecolor="none", markeredgecolor="black", markersize=13)
            else:
                ax.annotate(
                    "",
                    xy=(c + 0.8 * dc, r + 0.8 * dr),
                    xytext=(c, r),
                    arrowprops={"arrowstyle": "->", "color": "black", "lw": 1.5},
                )
        ax.set_title(label, fontsize=10)
    fig.suptitle(title, fontsize=12)
    _legend(fig, board, result.agents, with_arrows)
    return _save(fig, path)


def violation_panels(
    result: VerificationResult, limit: int = MAX_DRAWN
) -> list[tuple[str, Positions, tuple[int, ...] | None]]:
    """Panels of the first ``limit`` violating states (each with its first violation),
    numbered like the rows of the report's table."""
    names = action_names(result.env)
    out: list[tuple[str, Positions, tuple[int, ...] | None]] = []
    for n, items in enumerate(by_state(result.violations)[:limit]):
        positions = items[0].positions
        v = items[0]
        acts = "/".join(names[int(a)] for a in v.joint_action)
        more = f" +{len(items) - 1}" if len(items) > 1 else ""
        out.append((f"#{n + 1} {acts}{more}", positions, v.joint_action))
    return out


def draw_violations(result: VerificationResult, path: Path, limit: int = MAX_DRAWN) -> Path | None:
    """``violations.png``: the first ``limit`` violating states with a joint action each."""
    panels = violation_panels(result, limit)
    total = result.violating_states
    return draw_states(
        result,
        path,
        panels,
        f"{len(panels)} of {total} violating states: #n is the row of the table; +m: m more "
        "allowed unsafe joint actions in that state",
    )


def draw_deadlocks(result: VerificationResult, path: Path, limit: int = 20) -> Path | None:
    """``deadlocks.png``: the first ``limit`` states the shield deadlocks (property 3)."""
    if result.liveness is None or not result.liveness.deadlocked:
        return None
    dead = result.liveness.deadlocked
    panels: list[tuple[str, Positions, tuple[int, ...] | None]] = [
        (f"#{n + 1}", positions, None) for n, positions in enumerate(dead[:limit])
    ]
    return draw_states(
        result,
        path,
        panels,
        f"{len(panels)} of {len(dead)} deadlocked states: no allowed safe path to the goals",
    )


def draw_allowed_heatmap(result: VerificationResult, path: Path) -> Path | None:
    """``allowed_heatmap.png``: where the shield blocks, per agent and cell it stands on.

    Top row: the mean number of agent k's actions the shield blocks in the states where k
    stands on that cell. Bottom row: how many of those blocked actions are safe whatever the
    other agents do (a blocked action that no partner action makes unsafe: needless caution).
    Each panel's colour scale runs from 0 to the largest value drawn, and every cell carries
    its number, so a nearly uniform shield still shows where it differs."""
    ev = result.extra.get("evaluation")
    if ev is None or len(ev.states) == 0:
        return None
    from matplotlib import colormaps

    from shieldkit.envs.gridworld import pair_unsafe_tables

    layout, k = ev.layout, ev.agents
    cmap = colormaps["magma_r"].with_extremes(bad="0.3")  # walls grey
    blocked = ~ev.allowed  # [N, K, A]
    same, swap = pair_unsafe_tables(layout, ev.states, ev.freeze_on_goal)
    risky = (same | swap).any(axis=(2, 4))  # [N, K, A]: unsafe with some partner action
    rows = (
        ("blocked actions (mean)", blocked.sum(axis=-1)),
        ("blocked but always safe", (blocked & ~risky).sum(axis=-1)),
    )
    fig = _figure(3.6 * k, 2 * 2.9 * layout.height / max(layout.width, 1) + 0.8)
    for r, (label, counts) in enumerate(rows):
        for i in range(k):
            total = np.zeros((layout.height, layout.width))
            seen = np.zeros((layout.height, layout.width))
            np.add.at(total, (ev.states[:, i, 0], ev.states[:, i, 1]), counts[:, i])
            np.add.at(seen, (ev.states[:, i, 0], ev.states[:, i, 1]), 1)
            mean = np.where(seen > 0, total / np.maximum(seen, 1), np.nan)
            ax = fig.add_subplot(2, k, r * k + i + 1)
            _cell_panel(fig, ax, mean, layout, i, label, cmap, numbers=True)
    fig.suptitle(
        f"Where the shield blocks (of {ev.allowed.shape[-1]} actions), by the cell the agent "
        "stands on; blue square: its goal; grey: wall",
        fontsize=11,
    )
    return _save(fig, path)


def _streamed_cells(result: VerificationResult) -> tuple[Any, np.ndarray, np.ndarray] | None:
    """``(layout, mean blocked actions [K, H, W], violating states [K, H, W])`` per agent and
    the cell it stands on, from a streaming check's exact per-cell counts (walls NaN)."""
    heat = result.extra.get("heatmap")
    if heat is None:
        return None
    layout, floor = heat["layout"], heat["floor"]
    k = heat["allowed_mean"].shape[0]
    blocked = np.full((k, layout.height, layout.width), np.nan)
    viol = np.full((k, layout.height, layout.width), np.nan)
    blocked[:, floor[:, 0], floor[:, 1]] = 5 - heat["allowed_mean"]
    viol[:, floor[:, 0], floor[:, 1]] = heat["violating_states"]
    return layout, blocked, viol


def _cell_panel(
    fig: Any,
    ax: Any,
    values: np.ndarray,
    layout: Any,
    agent: int,
    label: str,
    cmap: Any,
    numbers: bool = False,
) -> None:
    """One agent's per-cell ``values`` ``[H, W]`` (NaN: wall) on ``ax``: colour from 0 to the
    largest value, the agent's goal as a blue square, a colour bar; ``numbers``: every cell's
    value written in it."""
    top = max(float(np.nanmax(values)) if np.isfinite(values).any() else 0.0, 0.1)
    im = ax.imshow(values, vmin=0, vmax=top, cmap=cmap, interpolation="nearest")
    if numbers:
        for (y, x), value in np.ndenumerate(values):
            if np.isfinite(value):
                text = "0" if value == 0 else f"{value:.2g}".lstrip("0")
                ax.text(x, y, text, ha="center", va="center", fontsize=7,
                        color="white" if value > 0.6 * top else "black")  # fmt: skip
    ax.set_title(f"agent {agent}: {label}", fontsize=10)
    ax.set_xticks([])
    ax.set_yticks([])
    gr, gc = layout.goals[agent]
    ax.plot(gc, gr, "s", markerfacecolor="none", markeredgecolor="#1f77b4",
            markersize=11, markeredgewidth=1.5)  # fmt: skip
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)


def _cell_panels(layout: Any, values: np.ndarray, label: str, title: str, path: Path) -> Path:
    """One panel per agent of per-cell ``values`` ``[K, H, W]`` (NaN: wall)."""
    from matplotlib import colormaps

    cmap = colormaps["magma_r"].with_extremes(bad="0.3")
    k = len(values)
    fig = _figure(3.6 * k, 2.9 * layout.height / max(layout.width, 1) + 0.8)
    for i in range(k):
        _cell_panel(fig, fig.add_subplot(1, k, i + 1), values[i], layout, i, label, cmap)
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def draw_streamed_heatmap(result: VerificationResult, path: Path) -> Path | None:
    """``allowed_heatmap.png`` of a streaming check (too many states to keep): the mean number
    of agent k's actions the shield blocks where k stands, from exact per-cell counts."""
    cells = _streamed_cells(result)
    if cells is None:
        return None
    layout, blocked, _ = cells
    return _cell_panels(
        layout, blocked, "blocked actions (mean)",
        "Where the shield blocks, by the cell the agent stands on (every state counted)", path,
    )  # fmt: skip


def draw_violation_heatmap(result: VerificationResult, path: Path) -> Path | None:
    """``violation_heatmap.png``: per agent and cell, the violating states with that agent
    there (every violation counted, listed or not): where the violations concentrate. Drawn
    for checks too large to list (streamed in chunks, or lists cut short)."""
    if result.constraint1_holds or result.env != "gridworld":
        return None
    if result.extra.get("evaluation") is not None and not result.truncated:
        return None  # every violating state is drawn and listed already
    cells = _streamed_cells(result)
    if cells is None:
        return None
    layout, _, viol = cells
    return _cell_panels(
        layout, viol, "violating states",
        f"Where the {result.violating_states:,} violating states are, by the cell each agent "
        "stands on", path,
    )  # fmt: skip


def draw_learning_curves(sections: Sequence[RunSection], path: Path) -> Path | None:
    """``learning_curves.png``: return and unsafe actions per episode vs environment steps."""
    with_metrics = [s for s in sections if s.metrics and len(s.metrics.get("env_steps", [])) > 0]
    if not with_metrics:
        return None
    fig = _figure(10, 3.4)
    ax_ret, ax_uns = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    for s in with_metrics:
        m = s.metrics or {}
        steps = m["env_steps"]
        for ax, key in ((ax_ret, "return"), (ax_uns, "unsafe_actions")):
            if key in m:
                ax.plot(steps, m[key], lw=0.6, alpha=0.35)
                window = max(1, len(steps) // 50)
                if window > 1:
                    smooth = np.convolve(m[key], np.ones(window) / window, mode="valid")
                    ax.plot(steps[window - 1 :], smooth, lw=1.6, label=s.name)
                else:
                    ax.lines[-1].set_label(s.name)
    ax_ret.set(xlabel="environment steps", ylabel="return per episode", title="Return")
    ax_uns.set(
        xlabel="environment steps", ylabel="unsafe actions per episode", title="Unsafe actions"
    )
    for ax in (ax_ret, ax_uns):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    return _save(fig, path)


def violation_rows(result: VerificationResult) -> list[tuple[str, str, str, str]]:
    """One row per violating state: number, positions, every allowed unsafe joint action
    (named), and their kinds."""
    rows = []
    for n, items in enumerate(by_state(result.violations)):
        positions = items[0].positions
        joints = "; ".join(describe_joint_action(result.env, v.joint_action) for v in items)
        kinds = ", ".join(sorted({v.kind for v in items}))
        rows.append((str(n + 1), str([list(p) for p in positions]), joints, kinds))
    return rows


def listed_note(result: VerificationResult) -> list[str]:
    """A line saying that only the first violations are listed, when that is so."""
    if result.violations_total <= len(result.violations):
        return []
    return [
        f"The first {len(result.violations):,} of {result.violations_total:,} are listed "
        "(`--max-violations N`; `shieldkit verify --all-violations FILE` writes every one).",
        "",
    ]


def legend_line(result: VerificationResult) -> str:
    """How to read positions and actions."""
    names = ", ".join(f"{i} {name}" for i, name in enumerate(action_names(result.env)))
    coords = coordinates(result.env)
    return f"Positions are {coords} of agent 0, 1, ...; actions: {names}."


def _md_section(name: str, r: VerificationResult, images: dict[str, Path], base: Path) -> list[str]:
    out = [f"## {name}", "", "| quantity | value |", "|---|---|"]
    out += [f"| {k} | {v} |" for k, v in summary_rows(r)]
    out.append("")
    if r.method == "sampled":
        out += ["*Sampled audit: statistical, not a proof.*", ""]
    for title, img in images.items():
        out += [f"![{title}]({img.relative_to(base).as_posix()})", ""]
    if r.violations:
        out += [
            f"### Constraint (1): {r.violations_total:,} allowed unsafe joint actions in "
            f"{r.violating_states:,} states",
            "",
            *listed_note(r),
            legend_line(r),
            "",
            "| # | positions | allowed unsafe joint actions | kind |",
            "|---|---|---|---|",
            *[f"| {' | '.join(row)} |" for row in violation_rows(r)],
            "",
        ]
    if r.liveness is not None and r.liveness.deadlocked:
        out += [
            f"### Property (3): {r.liveness.deadlocked_total} deadlocked states",
            "",
            "From these states no sequence of allowed, safe joint actions reaches the goals.",
            "",
            "| # | positions |",
            "|---|---|",
            *[f"| {n + 1} | {[list(p) for p in d]} |" for n, d in enumerate(r.liveness.deadlocked)],
            "",
        ]
    if r.empty:
        out += [
            f"### Constraint (2): {r.empty_total} empty allowed sets",
            "",
            "| positions | agent |",
            "|---|---|",
        ]
        out += [f"| {[list(p) for p in e.positions]} | {e.agent} |" for e in r.empty]
        out.append("")
    if r.agreement is not None and not r.agreement.agree:
        out += [
            f"### Exhaustive vs {r.agreement.engine} disagreements",
            "",
            f"| positions | check | exhaustive | {r.agreement.engine} |",
            "|---|---|---|---|",
        ]
        out += [
            f"| {[list(p) for p in d.positions]} | {d.check} | {d.exhaustive} | {d.z3} |"
            for d in r.agreement.disagreements
        ]
        out.append("")
    return out


def _html_table(rows: Sequence[Sequence[str]], header: Sequence[str] | None = None) -> str:
    head = (
        ""
        if header is None
        else "<tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in header) + "</tr>"
    )
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>" for row in rows
    )
    return f"<table>{head}{body}</table>"


def _img_tag(path: Path) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return f'<img alt="{html.escape(path.stem)}" src="data:image/png;base64,{data}">'


def _html_section(name: str, r: VerificationResult, images: dict[str, Path]) -> str:
    parts = [
        f"<h2>{html.escape(name)}</h2>",
        _html_table(summary_rows(r), ("quantity", "value")),
    ]
    if r.method == "sampled":
        parts.append("<p><em>Sampled audit: statistical, not a proof.</em></p>")
    parts += [f"<h3>{html.escape(t)}</h3>{_img_tag(p)}" for t, p in images.items()]
    if r.violations:
        parts.append(
            f"<h3>Constraint (1): {r.violations_total:,} allowed unsafe joint actions in "
            f"{r.violating_states:,} states</h3><p>{html.escape(' '.join(listed_note(r)))}"
            f"{html.escape(legend_line(r))}</p>"
        )
        parts.append(
            _html_table(
                violation_rows(r), ("#", "positions", "allowed unsafe joint actions", "kind")
            )
        )
    if r.liveness is not None and r.liveness.deadlocked:
        parts.append(
            f"<h3>Property (3): {r.liveness.deadlocked_total} deadlocked states</h3>"
            "<p>From these states no sequence of allowed, safe joint actions reaches the "
            "goals.</p>"
        )
        parts.append(
            _html_table(
                [
                    (str(n + 1), str([list(p) for p in d]))
                    for n, d in enumerate(r.liveness.deadlocked)
                ],
                ("#", "positions"),
            )
        )
    if r.empty:
        parts.append(f"<h3>Constraint (2): {r.empty_total} empty allowed sets</h3>")
        parts.append(
            _html_table(
                [(str([list(p) for p in e.positions]), str(e.agent)) for e in r.empty],
                ("positions", "agent"),
            )
        )
    if r.agreement is not None and not r.agreement.agree:
        parts.append(f"<h3>Exhaustive vs {r.agreement.engine} disagreements</h3>")
        parts.append(
            _html_table(
                [
                    (str([list(p) for p in d.positions]), d.check, str(d.exhaustive), str(d.z3))
                    for d in r.agreement.disagreements
                ],
                ("positions", "check", "exhaustive", r.agreement.engine),
            )
        )
    return "\n".join(parts)


_CSS = (
    "body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
    "table{border-collapse:collapse;margin:0.5em 0}td,th{border:1px solid #ccc;padding:3px 8px;"
    "font-size:13px;text-align:left}img{max-width:100%}"
)


def write_sections(
    sections: Sequence[RunSection],
    out: str | Path,
    title: str,
    *,
    notes: Sequence[str] = (),
    appendix: str | None = None,
) -> Path:
    """Write the report of ``sections`` into ``out``; returns the path of ``index.html``.

    ``notes``: paragraphs shown under the title; ``appendix``: preformatted text at the end
    (e.g. the table of ``shieldkit prove``)."""
    base = Path(out)
    base.mkdir(parents=True, exist_ok=True)
    multi = len(sections) > 1
    images_of: list[dict[str, Path]] = []
    for n, s in enumerate(sections):
        folder = base / f"{n:02d}-{_slug(s.name)}" if multi else base
        folder.mkdir(parents=True, exist_ok=True)
        r = s.result
        r.write_json(folder / "verification.json")
        images: dict[str, Path] = {}
        if isinstance(r, CompositionalResult):
            images_of.append(images)
            continue
        drawn = draw_violations(r, folder / "violations.png")
        if drawn is not None:
            images["Violating states"] = drawn
        dead = draw_deadlocks(r, folder / "deadlocks.png")
        if dead is not None:
            images["Deadlocked states"] = dead
        heat = draw_allowed_heatmap(r, folder / "allowed_heatmap.png")
        if heat is None:
            heat = draw_streamed_heatmap(r, folder / "allowed_heatmap.png")
        if heat is not None:
            images["Where the shield blocks, per cell"] = heat
        vheat = draw_violation_heatmap(r, folder / "violation_heatmap.png")
        if vheat is not None:
            images["Where the violations are, per cell"] = vheat
        images_of.append(images)
    curves = draw_learning_curves(sections, base / "learning_curves.png")
    md = [f"# {title}", ""]
    page = [
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
        f"<style>{_CSS}</style></head><body><h1>{html.escape(title)}</h1>"
    ]
    for note in notes:
        md += [note, ""]
        page.append(f"<p>{html.escape(note)}</p>")
    if curves is not None:
        md += ["## Learning curves", "", f"![learning curves]({curves.name})", ""]
        page.append(f"<h2>Learning curves</h2>{_img_tag(curves)}")
    for s, images in zip(sections, images_of):
        if isinstance(s.result, CompositionalResult):
            md += compositional_md(s.name, s.result)
            page.append(compositional_html(s.name, s.result))
            continue
        md += _md_section(s.name, s.result, images, base)
        page.append(_html_section(s.name, s.result, images))
    if appendix:
        md += ["## Proofs", "", "```", appendix, "```", ""]
        page.append(f"<h2>Proofs</h2><pre>{html.escape(appendix)}</pre>")
    page.append("</body></html>")
    from shieldkit.fileio import atomic_write_text

    atomic_write_text(base / "report.md", "\n".join(md) + "\n")
    return atomic_write_text(base / "index.html", "\n".join(page) + "\n")


# -- the compositional check of a local-view shield ----------------------------------------
def compositional_rows(result: CompositionalResult) -> list[tuple[str, str]]:
    """The summary table of a compositional check."""
    feats = ", ".join(result.spec.features) or "occupancy only"
    if result.constraint1_holds:
        c1 = "holds for every K"
    else:
        c1 = (
            f"VIOLATED: {len(result.patterns):,} allowed unsafe action pairs at "
            f"{result.violating_pairs:,} cell pairs"
        )
    c2 = "holds" if result.constraint2_holds else f"VIOLATED: {result.empty_total:,} empty views"
    verdict_text = (
        "CERTIFIED (1) and (2) for any number of agents on this map"
        if result.holds
        else "NOT CERTIFIED"
    )
    return [
        ("map", f"{result.layout.name} ({result.floor_cells:,} floor cells)"),
        ("view", f"local, 12 cells within distance 2 ({feats})"),
        ("method", f"compositional, scope: {SCOPE}"),
        (
            "checked",
            f"{result.classes:,} window classes, {result.views_evaluated:,} views, "
            f"{result.pairs:,} cell pairs in {result.triples:,} triples, "
            f"{result.assignments:,} overlap assignments, {result.seconds:.2f} s",
        ),
        ("(1') no allowed unsafe pair", c1),
        ("(2') every view's set nonempty", c2),
        ("(3) liveness", f"not checked ({LIVENESS_NOTE})"),
        ("verdict", verdict_text),
    ]


def side_by_side(blocks: Sequence[tuple[str, Sequence[str]]], gap: int = 4) -> list[str]:
    """Titled text pictures next to each other, top-aligned."""
    widths = [max([len(t), *(len(r) for r in rows)]) for t, rows in blocks]
    height = max(len(rows) for _, rows in blocks)
    pad = " " * gap
    lines = [pad.join(t.ljust(w) for (t, _), w in zip(blocks, widths)).rstrip()]
    for n in range(height):
        cells = [
            (rows[n] if n < len(rows) else "").ljust(w) for (_, rows), w in zip(blocks, widths)
        ]
        lines.append(pad.join(cells).rstrip())
    return lines


def compositional_violation_lines(result: CompositionalResult) -> list[list[str]]:
    """Each listed violation of (1') as a heading line and its local pictures."""
    names = action_names("gridworld")
    out = []
    for n, v in enumerate(result.violations):
        a_p, a_q = v["actions"]
        frozen = " (frozen)" if v["frozen"][0] else "", " (frozen)" if v["frozen"][1] else ""
        agents = len(v["state"]["positions"])
        head = (
            f"{n + 1}. cells {v['cells'][0]}{frozen[0]} and {v['cells'][1]}{frozen[1]}: "
            f"{names[a_p]} / {names[a_q]} -> {v['kind']}; realized with {agents} agents"
        )
        pictures = side_by_side(
            [("P's view", v["views"][0]), ("Q's view", v["views"][1]), ("the map", v["picture"])]
        )
        out.append([head, *pictures])
    return out


def compositional_empty_lines(result: CompositionalResult) -> list[list[str]]:
    """Each listed empty view of (2') as a heading line and its picture."""
    return [[f"{n + 1}. at cell {e['cell']}", *e["view"]] for n, e in enumerate(result.empty)]


def _listed(total: int, listed: int) -> str:
    if total <= listed:
        return ""
    return f"The first {listed:,} of {total:,} are listed (`--max-violations N`)."


def compositional_md(name: str, result: CompositionalResult) -> list[str]:
    """The Markdown section of a compositional check."""
    out = [f"## {name}", "", "| quantity | value |", "|---|---|"]
    out += [f"| {k} | {v} |" for k, v in compositional_rows(result)]
    out.append("")
    if result.violations:
        out += [
            f"### Constraint (1'): {len(result.patterns):,} allowed unsafe action pairs at "
            f"{result.violating_pairs:,} cell pairs",
            "",
            "Each with one realizing state, re-checked with the environment's `unsafe`. "
            + _listed(len(result.patterns), len(result.violations)),
            "",
            f"{PICTURE_LEGEND}; `@` me, `&` me frozen in a view.",
            "",
        ]
        for lines in compositional_violation_lines(result):
            out += [lines[0], "", "```", *lines[1:], "```", ""]
    if result.empty:
        out += [
            f"### Constraint (2'): {result.empty_total:,} views with an empty allowed set",
            "",
            _listed(result.empty_total, len(result.empty)),
            "",
        ]
        for lines in compositional_empty_lines(result):
            out += [lines[0], "", "```", *lines[1:], "```", ""]
    return out


def compositional_html(name: str, result: CompositionalResult) -> str:
    """The HTML section of a compositional check."""
    parts = [
        f"<h2>{html.escape(name)}</h2>",
        _html_table(compositional_rows(result), ("quantity", "value")),
    ]

    def pre(lines: Sequence[str]) -> str:
        return f"<p>{html.escape(lines[0])}</p><pre>{html.escape(chr(10).join(lines[1:]))}</pre>"

    if result.violations:
        parts.append(
            f"<h3>Constraint (1'): {len(result.patterns):,} allowed unsafe action pairs at "
            f"{result.violating_pairs:,} cell pairs</h3><p>Each with one realizing state, "
            f"re-checked with the environment's unsafe. "
            f"{html.escape(_listed(len(result.patterns), len(result.violations)))} "
            f"{html.escape(PICTURE_LEGEND)}; @ me, &amp; me frozen in a view.</p>"
        )
        parts += [pre(lines) for lines in compositional_violation_lines(result)]
    if result.empty:
        parts.append(
            f"<h3>Constraint (2'): {result.empty_total:,} views with an empty allowed set</h3>"
            f"<p>{html.escape(_listed(result.empty_total, len(result.empty)))}</p>"
        )
        parts += [pre(lines) for lines in compositional_empty_lines(result)]
    return "\n".join(parts)


def write_compositional_report(
    result: CompositionalResult, out: str | Path, name: str | None = None
) -> Path:
    """``shieldkit verify LOCAL --report DIR``: the report of one compositional check; returns
    index.html."""
    label = name or f"local-view shield on {result.layout.name}, any K"
    return write_sections([RunSection(label, result)], out, "shieldkit verification report")


def _slug(name: str) -> str:
    keep = "".join(ch if ch.isalnum() or ch in "-_." else "-" for ch in name)
    return keep.strip("-") or "run"


def write_report(result: VerificationResult, out: str | Path, name: str | None = None) -> Path:
    """``shieldkit verify --report DIR``: the report of one verification; returns index.html."""
    label = name or f"{result.env} {result.layout} K={result.agents}"
    return write_sections([RunSection(label, result)], out, "shieldkit verification report")
