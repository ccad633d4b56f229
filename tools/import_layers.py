"""Check the layering of docs/architecture.md: no shieldkit module imports one of a higher layer.

``LAYERS`` lists the layers from the bottom up, each with the module names it holds (a name
holds its submodules; the longest name that matches a module decides its layer, so
``shieldkit`` is the core's default). A module may import modules of its own layer and of the
layers below. Imports count as ``tools/import_cycles.py`` counts them: every ``import`` and
``from ... import`` wherever it stands, inside functions included, except those under
``if TYPE_CHECKING:`` (they never run). Prints each import that goes up and exits 1 if any.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from import_cycles import import_graph  # the sibling script, not a package

LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("leaves", ("shieldkit.contract", "shieldkit.errors", "shieldkit.untrusted")),
    ("envs", ("shieldkit.envs",)),
    ("core", ("shieldkit",)),
    ("verify", ("shieldkit.verify", "shieldkit.export")),
    (
        "learning from verification",
        (
            "shieldkit.cegis",
            "shieldkit.repair",
            "shieldkit.local_learning",
            "shieldkit.fleet_train",
        ),
    ),
    (
        "commands",
        ("shieldkit.train_command", "shieldkit.demo", "shieldkit.fleet_demo", "shieldkit.sweep"),
    ),
    ("cli", ("shieldkit.cli",)),
)
"""The layers, bottom first: (name, the modules it holds). ``shieldkit.export`` sits with
``verify`` because it writes the certificate into its artifacts (``verify.certificate``), and
``verify.command`` checks exported artifacts."""


def layer_of(module: str) -> int:
    """The index in ``LAYERS`` of ``module``'s layer: that of the longest name holding it."""
    best, depth = -1, -1
    for index, (_, names) in enumerate(LAYERS):
        for name in names:
            if (module == name or module.startswith(name + ".")) and len(name) > depth:
                best, depth = index, len(name)
    if best < 0:
        raise ValueError(f"{module} is in no layer of LAYERS")
    return best


def upward_imports(graph: dict[str, set[str]]) -> list[tuple[str, str]]:
    """The (importer, imported) pairs of ``graph`` whose imported module sits higher, sorted."""
    return sorted(
        (module, target)
        for module, targets in graph.items()
        for target in targets
        if layer_of(target) > layer_of(module)
    )


def main() -> int:
    graph = import_graph()
    found = upward_imports(graph)
    for module, target in found:
        below, above = LAYERS[layer_of(module)][0], LAYERS[layer_of(target)][0]
        print(f"{module} ({below}) imports {target} ({above})")
    print(f"{len(found)} upward import(s) among {len(graph)} modules in {len(LAYERS)} layers")
    return 1 if found else 0


if __name__ == "__main__":
    raise SystemExit(main())
