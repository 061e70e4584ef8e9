"""ONNX export of a weights folder: ``mfdgeo-export`` (``python -m mfdgeo.cli.export``).

    mfdgeo-export --load_weights_folder W --out model.onnx [--mode multi|mono|teacher]
                  [--height H --width W] [--batch N] [--no_check]

``--mode`` picks the network (default ``multi``):

- ``multi``: the pose net and the multi-frame network with its cost volume
  (a final, inconsistent or manydepth folder, this project's or ManyDepth's).
  Inputs ``image`` and ``source_image`` [B, 3, H, W], RGB in [0, 1] (the
  target frame and the frame before it), and ``K`` [B, 3, 3], the pinhole
  intrinsics in pixels at H x W (ManyDepth's normalised matrix times W in
  row 0 and H in row 1). The pose net runs inside the graph; the cost
  volume's depth bins are the folder's adaptive range as trained, baked in as
  constants (the model's metadata, ``mfdgeo.min_depth_bin`` and
  ``mfdgeo.max_depth_bin``, records them).
- ``mono``: the single-frame network, the folder's teacher (the one network
  of a stage-1 teacher folder). Input ``image`` [B, 3, H, W].
  ``teacher`` is the same export, under predict's name for that network.
  Unlike predict's ``--mode mono`` (ManyDepth's empty cost volume, which is
  not exported), ``mono`` here is the single-frame network.

Outputs of both: ``disp`` [B, 1, H, W], the sigmoid disparity at scale 0,
and ``depth`` [B, 1, H, W] from it (Monodepth2's mapping with the folder's
min_depth / max_depth). B is dynamic unless ``--batch N`` fixes it; H x W is
the folder's trained size unless ``--height`` / ``--width`` say otherwise
(multiples of 32, at least 64).

The exporter is ``torch.onnx.export(dynamo=True)`` at opset 18, traced with
the plain-torch cost volume (``mfdgeo.ops.use_backend("reference")``): only
standard ONNX ops, the warp as GridSample (the C++ kernels cannot be
exported). Then, unless ``--no_check``, onnxruntime runs the model on random
inputs of three seeds (batch 1 and 2) and its disparity is compared with
the library's torch inference (what predict computes); the largest absolute
difference is printed, and above 1e-4 the program ends with exit code 1 (the
model is kept, for inspection).

Bad input is one line and exit code 2: a missing folder, a folder without
the network of ``--mode`` (``--mode multi`` on a teacher folder), a size
that is not a multiple of 32 of at least 64, or the export extra not installed
(``pip install 'mfdgeo[export]'``: onnx, onnxruntime, onnxscript).
The library behind it: :mod:`mfdgeo.tasks.export`. Only the standard library
is imported before the flags are checked: ``--help`` never imports torch.
"""

from __future__ import annotations

from pathlib import Path

from mfdgeo.cli.runner import run_command
from mfdgeo.engine.options import HelpFormatter, OneLineParser

PROG = "python -m mfdgeo.cli.export"
# mfdgeo.tasks.export.MODES (a test checks): named here so that --help needs no torch.
MODES = ("mono", "multi", "teacher")
MIN_SIZE = 64  # mfdgeo.tasks.export.MIN_SIZE


class CheckFailed(RuntimeError):
    """onnxruntime's disparity is not torch's: a failed run (exit 1)."""


def build_parser() -> OneLineParser:
    p = OneLineParser(
        prog=PROG,
        description="Export a weights folder's network to ONNX and check it in onnxruntime.",
        formatter_class=HelpFormatter,
    )
    add = p.add_argument
    add(
        "--load_weights_folder",
        required=True,
        help="a weights folder (this project's or ManyDepth's)",
    )
    add("--out", required=True, help="the .onnx file to write")
    add(
        "--mode",
        choices=MODES,
        default="multi",
        help="multi: pose net + multi-frame network (two frames and K); mono: the "
        "single-frame network, the teacher (teacher: the same)",
    )
    add(
        "--height",
        type=int,
        default=None,
        help="input height, a multiple of 32, >= 64 (default: trained)",
    )
    add(
        "--width",
        type=int,
        default=None,
        help="input width, a multiple of 32, >= 64 (default: trained)",
    )
    add(
        "--batch", type=int, default=None, help="a fixed batch size (default: a dynamic batch axis)"
    )
    add(
        "--check",
        action="store_true",
        default=True,
        help="compare onnxruntime with torch on random inputs (the default)",
    )
    add("--no_check", dest="check", action="store_false", help="skip the comparison")
    return p


def problems(args) -> list[str]:
    """What is wrong with the flags before torch is imported, each a line."""
    found = []
    if not Path(args.load_weights_folder).is_dir():
        found.append(f"--load_weights_folder: no such folder {args.load_weights_folder}")
    for flag, value in (("--height", args.height), ("--width", args.width)):
        if value is not None and (value < MIN_SIZE or value % 32):
            found.append(f"{flag} must be a multiple of 32 of at least {MIN_SIZE}, got {value}")
    if args.batch is not None and args.batch < 1:
        found.append(f"--batch must be >= 1, got {args.batch}")
    if Path(args.out).is_dir():
        found.append(f"--out: {args.out} is a folder; give the .onnx file to write")
    return found


def shapes(result: dict) -> str:
    """The model's inputs and outputs, e.g. ``image [batch, 3, 192, 640]``."""
    B, H, W = result["batch"], result["height"], result["width"]
    B = "batch" if B == "dynamic" else B
    of = {"image": [B, 3, H, W], "source_image": [B, 3, H, W], "K": [B, 3, 3]}
    inputs = ", ".join(f"{name} {of[name]}" for name in result["inputs"])
    outputs = ", ".join(f"{name} {[B, 1, H, W]}" for name in result["outputs"])
    return f"inputs {inputs}; outputs {outputs}".replace("'", "")


def run(args) -> dict:
    """:func:`main` once the flags are checked: exports, prints what it
    wrote and the check's difference; CheckFailed above the tolerance."""
    from mfdgeo.tasks.export import export_onnx

    result = export_onnx(
        args.load_weights_folder,
        args.out,
        args.mode,
        args.height,
        args.width,
        batch=args.batch,
        check=args.check,
    )
    bins = ""
    if "min_depth_bin" in result:
        bins = f", depth bins {result['min_depth_bin']:.4g}-{result['max_depth_bin']:.4g} fixed"
    print(
        f"export: wrote {result['out']} (--mode {result['mode']}: {shapes(result)}; "
        f"opset {result['opset']}{bins}) in {result['export_seconds']:.1f} s"
    )
    check = result.get("check")
    if check is None:
        return result
    seeds = ", ".join(f"{r['seed']} (B={r['batch']})" for r in check["per_seed"])
    line = (
        f"onnxruntime vs torch: disparity max abs difference {check['max_abs_diff']:.3g} "
        f"on seeds {seeds}, tolerance {check['tolerance']:g}"
    )
    if not check["passed"]:
        raise CheckFailed(f"{line}: the model differs from torch (kept at {result['out']})")
    print(f"export: {line}: ok")
    return result


def main(argv=None) -> dict:
    """Runs the command line; returns :func:`mfdgeo.tasks.export.export_onnx`'s result."""
    from mfdgeo.cli.openmp import passive_waiting_by_default

    passive_waiting_by_default()  # before torch starts its OpenMP runtime
    parser = build_parser()
    args = parser.parse_checked(argv, problems)
    return run_command(PROG, lambda: run(args))


if __name__ == "__main__":
    main()
