"""Figure 2 (gridworld) and Figure 3 (Overcooked) from the aggregate (matplotlib, imported
when drawn)."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np

from shieldkit.fileio import atomic_write_bytes
from shieldkit.sweep.grid import DOMAINS


def plot_figures(agg: dict[str, Any], out: Path) -> list[Path]:
    """Figure 2 (gridworld) and Figure 3 (Overcooked) as PNGs: unsafe actions and reward."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    titles = {d.name: d.title for d in DOMAINS}
    colors = {
        "shielded": "tab:blue",
        "unshielded": "tab:orange",
        "reward-aug": "tab:green",
        "cegis": "tab:purple",
    }
    figs = [
        ("figure2.png", [d for d in agg if d == "isr"]),
        ("figure3.png", [d for d in agg if d != "isr"]),
    ]
    written = []
    for fname, doms in figs:
        if not doms:
            continue
        fig, axes = plt.subplots(2, len(doms), figsize=(5.5 * len(doms), 6.5), squeeze=False)
        for col, dom in enumerate(doms):
            for row, (key, label) in enumerate(
                (("unsafe", "unsafe actions / episode"), ("return", "episode reward"))
            ):
                ax = axes[row][col]
                for method, e in agg[dom].items():
                    x = np.array(e["grid"])
                    m = np.array([np.nan if v is None else v for v in e[key]["mean"]])
                    s = np.array([0.0 if v is None else v for v in e[key]["se"]])
                    ax.plot(x, m, label=method, color=colors.get(method))
                    ax.fill_between(x, m - s, m + s, alpha=0.25, color=colors.get(method))
                ax.set_xlabel("environment steps")
                ax.set_ylabel(label)
                ax.set_title(titles.get(dom, dom), fontsize=10)
                ax.grid(alpha=0.3)
        axes[0][0].legend()
        fig.tight_layout()
        path = out / fname
        buf = io.BytesIO()
        fig.savefig(buf, format=path.suffix.lstrip(".") or "png", dpi=110)
        atomic_write_bytes(path, buf.getvalue())
        plt.close(fig)
        written.append(path)
    return written
