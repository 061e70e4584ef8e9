"""The package's shape, read from its source: imports run one way
(docs/design.md: mfdgeo.cli -> mfdgeo.tasks -> mfdgeo.engine -> mfdgeo.data,
all above mfdgeo.models -> mfdgeo's core -> mfdgeo.ops -> mfdgeo._C) and no
module imports itself through a cycle."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODULES = {
    ".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"): p
    for p in sorted((ROOT / "mfdgeo").rglob("*.py"))
}

# The networks and the training wing's four packages sit above the core
# (geometry, losses, masks, metrics, io, ops), in this order from the bottom:
# each imports only its own package or those below it.
TRAINING_LAYERS = ("mfdgeo.data", "mfdgeo.engine", "mfdgeo.tasks", "mfdgeo.cli")
WINGS = ("mfdgeo.models", *TRAINING_LAYERS)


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


def test_no_import_cycle():
    edges = {name: imports_of(name) for name in MODULES}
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
            assert not any(d.startswith(TRAINING_LAYERS) for d in deps), name
    # The leaves of mfdgeo.ops: the checks import nothing of the project, the
    # projection helpers only the checks, the reference only leaves.
    assert imports_of("mfdgeo.ops._checks") == set()
    assert imports_of("mfdgeo.ops._projection") == {"mfdgeo.ops._checks"}
    leaves = {"mfdgeo.ops._checks", "mfdgeo.ops._projection", "mfdgeo.geometry"}
    assert imports_of("mfdgeo.ops.reference") <= leaves
    # Geometry, masks, metrics and the data code never reach mfdgeo.ops.
    pure = ["mfdgeo.geometry", "mfdgeo.masks", "mfdgeo.metrics"]
    pure += [name for name in MODULES if name.startswith("mfdgeo.data")]
    for name in pure:
        assert not any(d.startswith("mfdgeo.ops") for d in imports_of(name)), name


def training_layer(name: str) -> int | None:
    """0 for mfdgeo.data up to 3 for mfdgeo.cli; None outside the training wing."""
    for layer, package in enumerate(TRAINING_LAYERS):
        if name == package or name.startswith(package + "."):
            return layer
    return None


def test_the_training_wing_imports_downwards_only():
    """No module of a layer imports one of a higher layer: the data never
    reaches the engine, the engine never the tasks, the library never a
    command line (mfdgeo.cli)."""
    wing = [name for name in MODULES if training_layer(name) is not None]
    assert len(wing) > 30  # the table follows the code
    for name in wing:
        for dep in imports_of(name):
            if training_layer(dep) is not None:
                assert training_layer(dep) <= training_layer(name), f"{name} imports {dep}"


def test_every_command_line_runs_as_a_module():
    """``python -m mfdgeo.cli.<name>`` runs main(): each command line ends
    with the __main__ guard (a test calling main() directly would not see it
    missing)."""
    helpers = {"mfdgeo.cli", "mfdgeo.cli.console", "mfdgeo.cli.openmp", "mfdgeo.cli.runner"}
    command_lines = [n for n in MODULES if n.startswith("mfdgeo.cli") and n not in helpers]
    assert len(command_lines) == 10, command_lines
    for name in command_lines:
        tree = ast.parse(MODULES[name].read_text())
        guards = [
            node
            for node in tree.body
            if isinstance(node, ast.If) and "__main__" in ast.unparse(node.test)
        ]
        assert guards and "main()" in ast.unparse(guards[-1]), name


def test_the_library_never_exits():
    """Only a command line turns an error into an exit code: nothing below
    mfdgeo.cli raises SystemExit or calls sys.exit / exit."""
    for name, path in MODULES.items():
        if name.startswith("mfdgeo.cli"):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Name) and node.id == "SystemExit":
                raise AssertionError(f"{name}: SystemExit, line {node.lineno}")
            if isinstance(node, ast.Call) and ast.unparse(node.func) in ("sys.exit", "exit"):
                raise AssertionError(f"{name}: {ast.unparse(node.func)}, line {node.lineno}")


def test_a_projects_own_models_and_train_folders_do_not_shadow_ours(tmp_path):
    """The networks and the training wing are mfdgeo.models and mfdgeo.engine (...):
    a user's project with its own top-level models/ and train/ packages (which
    fail on import here) first on the path imports ours, and theirs stays theirs."""
    import subprocess
    import sys

    for name in ("models", "train"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "__init__.py").write_text(f"NAME = 'the project\\'s own {name}'\n")
        (tmp_path / name / "networks.py").write_text("raise ImportError('not ours')\n")
    code = (
        "import mfdgeo.engine.trainer, mfdgeo.engine.networks, mfdgeo.models\n"
        "import models, train\n"
        "assert mfdgeo.models.PoseNet and models.NAME.endswith('models'), models.__file__\n"
        "assert train.NAME.endswith('train'), train.__file__\n"
        "print(mfdgeo.engine.networks.__file__)\n"
    )
    env = {"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin"}
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, env=env
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().startswith(str(ROOT / "mfdgeo" / "engine")), done.stdout


def _lines(path: Path) -> int:
    return len(path.read_text().splitlines())


def test_the_code_stays_in_readable_pieces():
    """No module over 600 lines, no function over 120, a Trainer under 400
    and no package folder with over 40 % of the package's lines (issue 30)."""
    sizes = {name: _lines(path) for name, path in MODULES.items()}
    assert max(sizes.values()) <= 600, max(sizes.items(), key=lambda item: item[1])
    long = {}
    for name, path in MODULES.items():
        for node in ast.walk(ast.parse(path.read_text())):
            length = getattr(node, "end_lineno", 0) - getattr(node, "lineno", 0) + 1
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and length > 120:
                long[f"{name}.{node.name}"] = length
            if isinstance(node, ast.ClassDef) and node.name == "Trainer":
                assert length <= 400, f"{name}.Trainer: {length} lines"
    assert not long, long
    total = sum(sizes.values())
    folders = {}
    for name, size in sizes.items():
        parts = name.split(".")
        if len(parts) > 2 and (ROOT / "mfdgeo" / parts[1]).is_dir():
            folders[parts[1]] = folders.get(parts[1], 0) + size
    assert len(folders) >= 6  # ops, models and the four packages of the training wing
    assert max(folders.values()) <= 0.4 * total, folders
