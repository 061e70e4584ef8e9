"""The package's shape, read from its source: imports run one way
(docs/design.md: mfdgeo.train -> mfdgeo.models -> mfdgeo's core -> mfdgeo.ops
-> mfdgeo._C) and the core has no cycle."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODULES = {
    ".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"): p
    for p in sorted((ROOT / "mfdgeo").rglob("*.py"))
}

# The networks and the training wing sit above the core (geometry, losses,
# masks, metrics, ops).
WINGS = ("mfdgeo.models", "mfdgeo.train")


def imports_of(name: str) -> set[str]:
    """The modules of this repository that module ``name`` imports, at any
    depth of its code (function-level imports count too). ``from p import m``
    depends on the submodule m where m is one, else on p."""
    path = MODULES[name]
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            target = node.module or ""
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            for alias in node.names:
                found.add(
                    f"{target}.{alias.name}" if f"{target}.{alias.name}" in MODULES else target
                )
    return {m for m in found if m in MODULES and m != name}


def test_mfdgeo_has_no_import_cycle():
    edges = {name: imports_of(name) for name in MODULES if not name.startswith(WINGS)}
    state = {}

    def visit(node, path):
        state[node] = "open"
        for nxt in sorted(edges[node]):
            assert state.get(nxt) != "open", "import cycle: " + " -> ".join([*path, node, nxt])
            if nxt not in state:
                visit(nxt, [*path, node])
        state[node] = "done"

    for node in sorted(edges):
        if node not in state:
            visit(node, [])


def test_dependencies_run_one_way():
    for name in MODULES:
        deps = imports_of(name)
        if not name.startswith(WINGS):
            assert not any(d.startswith(WINGS) for d in deps), name
        if name.startswith("mfdgeo.models"):
            assert not any(d.startswith("mfdgeo.train") for d in deps), name
    # The leaves of mfdgeo.ops: the checks import nothing of the project, the
    # projection helpers only the checks, the reference only leaves.
    assert imports_of("mfdgeo.ops._checks") == set()
    assert imports_of("mfdgeo.ops._projection") == {"mfdgeo.ops._checks"}
    leaves = {"mfdgeo.ops._checks", "mfdgeo.ops._projection", "mfdgeo.geometry"}
    assert imports_of("mfdgeo.ops.reference") <= leaves
    # Geometry, masks, metrics and the data code never reach mfdgeo.ops.
    pure = ["mfdgeo.geometry", "mfdgeo.masks", "mfdgeo.metrics"]
    pure += [name for name in MODULES if name.startswith("mfdgeo.train.datasets")]
    for name in pure:
        assert not any(d.startswith("mfdgeo.ops") for d in imports_of(name)), name
