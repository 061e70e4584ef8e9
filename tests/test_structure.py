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


# The training wing: command-line modules (argument parsing and one call into
# the library) above a library in layers, each importing only its own layer
# or those below. A new module must be placed here.
COMMAND_LINES = {
    f"mfdgeo.train.{name}"
    for name in (
        "train", "evaluate", "predict", "make_masks", "pipeline", "synthetic", "export_gt",
        "demo", "console",
    )
}  # fmt: skip
TRAIN_LAYERS = {
    # data: files on disk, datasets, the recipes' table
    "mfdgeo.train.datasets": 0, "mfdgeo.train.kitti_format": 0, "mfdgeo.train.data": 0,
    "mfdgeo.train.mask_store": 0, "mfdgeo.train.motion_truth": 0, "mfdgeo.train.scenes": 0,
    "mfdgeo.train.logging": 0, "mfdgeo.train.recipes": 0, "mfdgeo.train.openmp": 0,
    # networks, options and configs, checkpoints, losses
    "mfdgeo.train.networks": 1, "mfdgeo.train.checkpoint": 1, "mfdgeo.train.options": 1,
    "mfdgeo.train.config": 1, "mfdgeo.train.objectives": 1, "mfdgeo.train.step_inputs": 1,
    # what runs the networks: evaluation, stage 3, prediction, training
    "mfdgeo.train.evaluation": 2, "mfdgeo.train.inconsistency": 2,
    "mfdgeo.train.prediction": 2, "mfdgeo.train.hooks": 2, "mfdgeo.train.trainer": 2,
    "mfdgeo.train.diagnosis": 2,
    # the four stages in order
    "mfdgeo.train.stages": 3,
}  # fmt: skip


def train_layer(name: str) -> int | None:
    for prefix, layer in TRAIN_LAYERS.items():
        if name == prefix or name.startswith(prefix + "."):
            return layer
    return None


def test_the_training_library_never_imports_a_command_line():
    library = [n for n in MODULES if n.startswith("mfdgeo.train.") and n not in COMMAND_LINES]
    assert library
    for name in library:
        assert not imports_of(name) & COMMAND_LINES, name
    for name in COMMAND_LINES:
        assert name in MODULES, name  # the table follows the code
        assert not imports_of(name) & COMMAND_LINES, name


def test_every_command_line_runs_as_a_module():
    """``python -m mfdgeo.train.<name>`` runs main(): each command line ends
    with the __main__ guard (a test calling main() directly would not see it
    missing)."""
    for name in COMMAND_LINES - {"mfdgeo.train.console"}:
        tree = ast.parse(MODULES[name].read_text())
        guards = [
            node
            for node in tree.body
            if isinstance(node, ast.If) and "__main__" in ast.unparse(node.test)
        ]
        assert guards and "main()" in ast.unparse(guards[-1]), name


def test_the_training_library_is_layered():
    for name in MODULES:
        if not name.startswith("mfdgeo.train.") or name in COMMAND_LINES:
            continue
        layer = train_layer(name)
        assert layer is not None, f"{name}: not in TRAIN_LAYERS"
        for dep in imports_of(name):
            if dep.startswith("mfdgeo.train."):
                assert train_layer(dep) <= layer, f"{name} (layer {layer}) imports {dep}"


def test_a_projects_own_models_and_train_folders_do_not_shadow_ours(tmp_path):
    """The networks and the training wing are mfdgeo.models and mfdgeo.train:
    a user's project with its own top-level models/ and train/ packages (which
    fail on import here) first on the path imports ours, and theirs stays theirs."""
    import subprocess
    import sys

    for name in ("models", "train"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "__init__.py").write_text(f"NAME = 'the project\\'s own {name}'\n")
        (tmp_path / name / "networks.py").write_text("raise ImportError('not ours')\n")
    code = (
        "import mfdgeo.train.trainer, mfdgeo.train.networks, mfdgeo.models\n"
        "import models, train\n"
        "assert mfdgeo.models.PoseNet and models.NAME.endswith('models'), models.__file__\n"
        "assert train.NAME.endswith('train'), train.__file__\n"
        "print(mfdgeo.train.networks.__file__)\n"
    )
    env = {"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin"}
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, env=env
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().startswith(str(ROOT / "mfdgeo" / "train")), done.stdout
