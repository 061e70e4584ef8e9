"""ONNX export of a weights folder's networks, checked in onnxruntime: the
library behind ``mfdgeo-export`` (``python -m mfdgeo.cli.export``).

Two graphs (``mode``):

- ``"mono"`` (also ``"teacher"``, predict's name for the same network): the
  single-frame network, the folder's teacher (a stage-1 teacher folder has
  only this one; a final / inconsistent / manydepth folder has it beside its
  multi-frame network). Input ``image`` [B, 3, H, W] in [0, 1].
  predict's ``--mode mono`` (ManyDepth's empty cost volume) is not exported:
  an empty cost volume is a multi-frame network fed no motion, not a
  single-frame network.
- ``"multi"``: the pose net and the multi-frame network with its cost volume,
  exactly :func:`mfdgeo.engine.networks.predict_depth` in mode
  ``multi_frame`` (the frame before the target as the one lookup frame, as
  predict's ``--mode multi``). Inputs ``image`` and ``source_image``
  [B, 3, H, W] in [0, 1] (the target and the frame before it) and ``K``
  [B, 3, 3], the pinhole intrinsics in pixels at H x W. The cost volume's
  depth range is the folder's adaptive bins (``nets.bins`` as trained),
  baked into the graph as constants and recorded in the model's metadata.

Outputs of both: ``disp`` [B, 1, H, W], the sigmoid disparity of scale 0,
and ``depth`` [B, 1, H, W], Monodepth2's depth of it (the folder's
min_depth / max_depth; its unit is the network's, metres only up to scale).
The batch axis is dynamic (``batch=None``) or fixed; H and W are fixed at
export (default: the size the folder was trained at; multiples of 32).

How: ``torch.onnx.export(dynamo=True)`` (torch.export, then onnxscript's
translation), opset 18 (GridSample needs >= 16). The C++ cost volume cannot
be exported, so the graph is traced under ``mfdgeo.ops.use_backend("reference")``
with the network's own backend set to ``"reference"``: the plain-torch cost
volume, whose warp is ``grid_sample`` (ONNX GridSample). The one op without an
ONNX translation, ``linalg_inv_ex`` (the cost volume inverts K), is given one
here: the closed-form inverse of a 3 x 3 matrix (:func:`_inverse_3x3`).
The legacy TorchScript exporter (``dynamo=False``) has no translation for it
either, so it is not a fallback.

:func:`check_onnx` then runs the model in onnxruntime on random inputs of
several seeds and batch sizes and compares its disparity with the library's
own inference in torch (the C++ kernels where built): what ``predict`` gives.
"""

from __future__ import annotations

import importlib
import logging
import os
import time
import warnings
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
from torch import nn

from mfdgeo.engine.checkpoint import load_networks
from mfdgeo.engine.networks import Networks, predict_depth
from mfdgeo.io import temporary_path

MODES = ("mono", "multi", "teacher")
GRAPHS = {"mono": "mono", "teacher": "mono", "multi": "multi"}  # --mode -> the graph
OPSET = 18
MIN_SIZE = 64  # the smallest height and width the networks take
TOLERANCE = 1e-4  # the largest |disp_onnx - disp_torch| a check accepts
EXPORTER = "torch.onnx.export(dynamo=True)"
EXTRAS = ("onnx", "onnxruntime", "onnxscript")
INSTALL_HINT = "install mfdgeo[export]: pip install 'mfdgeo[export]'"
INPUTS = {"mono": ("image",), "multi": ("image", "source_image", "K")}
OUTPUTS = ("disp", "depth")
CHECK_SEEDS = (0, 1, 2)
# ManyDepth's normalised KITTI intrinsics: the checks' cameras, jittered per seed.
KITTI_K = ((0.58, 0.0, 0.5), (0.0, 1.92, 0.5), (0.0, 0.0, 1.0))


def require_extras() -> None:
    """ValueError naming the extra when onnx, onnxruntime or onnxscript (the
    exporter's translator) cannot be imported: a command line ends with that
    one line."""
    for name in EXTRAS:
        try:
            importlib.import_module(name)
        except ImportError as error:
            raise ValueError(f"ONNX export needs {name} ({error}): {INSTALL_HINT}") from None


def check_mode(mode: str) -> str:
    """``mode``, one of MODES; ValueError otherwise."""
    if mode not in MODES:
        raise ValueError(f"--mode must be one of {MODES}, got {mode!r}")
    return mode


def check_size(height: int, width: int) -> tuple[int, int]:
    """(height, width), multiples of 32 (the encoders halve the image five
    times) of at least 64 (the decoder's reflection padding needs two rows and
    columns at 1/32); ValueError naming the flag otherwise."""
    for flag, value in (("--height", height), ("--width", width)):
        if isinstance(value, bool) or not isinstance(value, int) or value < MIN_SIZE or value % 32:
            raise ValueError(
                f"{flag} must be a multiple of 32 of at least {MIN_SIZE}, got {value!r}"
            )
    return height, width


class SingleFrameGraph(nn.Module):
    """What the "mono" model computes: the teacher's disparity and depth."""

    def __init__(self, nets: Networks):
        super().__init__()
        self.teacher = nets.teacher
        self.nets = nets  # not a module: its networks are this module's children

    def forward(self, image):
        out = predict_depth(self.nets, image, None, mode="teacher")
        return out["disp"], out["depth"]


class MultiFrameGraph(nn.Module):
    """What the "multi" model computes: predict_depth's multi-frame depth of
    ``image`` matched against ``source_image`` (offset -1), the poses from
    the pose net inside the graph."""

    def __init__(self, nets: Networks):
        super().__init__()
        self.depth, self.pose = nets.depth, nets.pose
        self.nets = nets

    def forward(self, image, source_image, K):
        out = predict_depth(self.nets, image, K, {-1: source_image}, mode="multi_frame")
        return out["disp"], out["depth"]


def graph_of(nets: Networks, mode: str, folder="the weights folder") -> nn.Module:
    """The module to export for ``mode``; ValueError when the folder's recipe
    has no such network (a teacher folder has no multi-frame network)."""
    graph = GRAPHS[check_mode(mode)]
    if graph == "multi":
        if nets.depth is None or nets.pose is None:
            raise ValueError(
                f"--mode multi: '{folder}' has no multi-frame network (a teacher folder?); "
                "try --mode mono"
            )
        return MultiFrameGraph(nets).eval()
    if nets.teacher is None:
        raise ValueError(f"--mode {mode}: '{folder}' has no single-frame network (teacher)")
    return SingleFrameGraph(nets).eval()


def example_inputs(mode: str, batch: int, height: int, width: int, seed: int = 0) -> dict:
    """{input name: float32 tensor} of the graph of ``mode``: images uniform in
    [0, 1] and KITTI-like pixel intrinsics whose focal lengths and centre move
    with the seed, so that no check sees only one camera."""
    g = torch.Generator().manual_seed(seed)
    inputs = {"image": torch.rand(batch, 3, height, width, generator=g)}
    if GRAPHS[mode] == "multi":
        inputs["source_image"] = torch.rand(batch, 3, height, width, generator=g)
        K = torch.tensor(KITTI_K).repeat(batch, 1, 1)
        K[:, :2, :] *= torch.tensor([width, height], dtype=torch.float32)[None, :, None]
        jitter = 1 + 0.1 * (torch.rand(batch, 2, 2, generator=g) - 0.5)
        K[:, 0, 0], K[:, 1, 1] = K[:, 0, 0] * jitter[:, 0, 0], K[:, 1, 1] * jitter[:, 0, 1]
        K[:, 0, 2], K[:, 1, 2] = K[:, 0, 2] * jitter[:, 1, 0], K[:, 1, 2] * jitter[:, 1, 1]
        inputs["K"] = K
    return inputs


def _inverse_3x3(A, check_errors: bool = False):
    """ONNX translation of ``aten.linalg_inv_ex`` for [..., 3, 3] matrices
    (the intrinsics the cost volume inverts; ONNX has no inverse op): the
    adjugate over the determinant, and ``info`` 0. A singular K, which torch
    refuses with a ValueError, gives inf or NaN here: a graph has no error
    path."""
    import onnx_ir as ir
    from onnxscript import opset18 as op

    lead = op.Shape(A, end=-2)
    flat = op.Reshape(A, op.Concat(lead, op.Constant(value_ints=[9]), axis=0))
    a, b, c, d, e, f, g, h, i = (
        op.Gather(flat, op.Constant(value_int=k), axis=-1) for k in range(9)
    )
    rows = ((e, i, f, h), (c, h, b, i), (b, f, c, e), (f, g, d, i), (a, i, c, g), (c, d, a, f))
    rows += ((d, h, e, g), (b, g, a, h), (a, e, b, d))
    cofactors = [op.Sub(op.Mul(p, q), op.Mul(r, s)) for p, q, r, s in rows]
    det = op.Add(op.Add(op.Mul(a, cofactors[0]), op.Mul(b, cofactors[3])), op.Mul(c, cofactors[6]))
    last = op.Constant(value_ints=[-1])
    adjugate = op.Concat(*(op.Unsqueeze(x, last) for x in cofactors), axis=-1)
    inverse = op.Reshape(op.Div(adjugate, op.Unsqueeze(det, last)), op.Shape(A))
    info = op.ConstantOfShape(lead, value=ir.tensor([0], dtype=ir.DataType.INT32))
    return inverse, info


@contextmanager
def _reference_cost_volume(nets: Networks):
    """The plain-torch cost volume for every op call in the block, the
    network's own backend included (it may name "cpp"), restored after."""
    import mfdgeo.ops as ops

    backend = None if nets.depth is None else nets.depth.cost_volume_backend
    if nets.depth is not None:
        nets.depth.cost_volume_backend = "reference"
    try:
        with ops.use_backend("reference"):
            yield
    finally:
        if nets.depth is not None:
            nets.depth.cost_volume_backend = backend


@contextmanager
def _quiet_exporter():
    """The exporter's progress lines and its warnings about what it skips
    (torchvision's ops, shapes it does not fold) are not the user's concern."""
    loggers = [logging.getLogger(name) for name in ("torch.onnx", "onnxscript", "onnx_ir")]
    levels = [logger.level for logger in loggers]
    for logger in loggers:
        logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        for logger, level in zip(loggers, levels, strict=True):
            logger.setLevel(level)


def export_graph(nets: Networks, mode: str, out, height: int, width: int, batch=None) -> dict:
    """Writes the ONNX model of ``mode`` for ``nets`` to ``out``; returns
    what it wrote (names, shapes, opset, bins). ``batch``: None for a dynamic
    batch axis, else the fixed batch size."""
    graph = graph_of(nets, mode)
    names = INPUTS[GRAPHS[mode]]
    # torch.export takes sizes 0 and 1 for constants: a dynamic axis is traced at 2.
    inputs = example_inputs(mode, 2 if batch is None else batch, height, width)
    dynamic = None
    if batch is None:
        axis = torch.export.Dim("batch", min=1)
        dynamic = tuple({0: axis} for _ in names)
    with _reference_cost_volume(nets), torch.no_grad(), _quiet_exporter():
        program = torch.onnx.export(
            graph,
            tuple(inputs[name] for name in names),
            dynamo=True,
            opset_version=OPSET,
            input_names=list(names),
            output_names=list(OUTPUTS),
            dynamic_shapes=dynamic,
            custom_translation_table={torch.ops.aten.linalg_inv_ex.default: _inverse_3x3},
            verbose=False,
        )
    info = {
        "mode": mode,
        "graph": GRAPHS[mode],
        "height": height,
        "width": width,
        "batch": "dynamic" if batch is None else batch,
        "inputs": list(names),
        "outputs": list(OUTPUTS),
        "opset": OPSET,
        "exporter": EXPORTER,
        "min_depth": nets.min_depth,
        "max_depth": nets.max_depth,
    }
    if GRAPHS[mode] == "multi":
        info["min_depth_bin"] = float(nets.min_depth_bin)
        info["max_depth_bin"] = float(nets.max_depth_bin)
        info["num_depth_bins"] = nets.depth.num_depth_bins
    program.model.metadata_props.update({f"mfdgeo.{k}": str(v) for k, v in info.items()})
    # Written beside the target and renamed when complete: a failed export
    # leaves no half-written model under the name.
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = temporary_path(out)
    try:
        program.save(str(partial), external_data=False)
        os.replace(partial, out)
    finally:
        partial.unlink(missing_ok=True)
    return info


def check_onnx(path, nets: Networks, mode: str, seeds=CHECK_SEEDS, threads=None) -> dict:
    """Runs the model at ``path`` in onnxruntime on :func:`example_inputs` of
    each seed (batch 1, 2, 1, ...; batch fixed at export is kept) and
    compares its disparity with :func:`predict_depth` of ``nets`` in torch.

    Returns {"max_abs_diff": the largest |disp| difference over all seeds,
    "per_seed": [{"seed", "batch", "max_abs_diff"}, ...], "tolerance",
    "passed": max_abs_diff <= TOLERANCE}.
    """
    import onnxruntime as ort

    options = ort.SessionOptions()
    if threads is not None:
        options.intra_op_num_threads = threads
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    first = session.get_inputs()[0]
    height, width = first.shape[2], first.shape[3]
    fixed = first.shape[0] if isinstance(first.shape[0], int) else None
    graph = graph_of(nets, mode)
    names = INPUTS[GRAPHS[mode]]
    per_seed = []
    for index, seed in enumerate(seeds):
        batch = fixed or 1 + index % 2
        inputs = example_inputs(mode, batch, height, width, seed=seed)
        with torch.no_grad():
            expected = graph(*(inputs[name] for name in names))[0].numpy()
        got = session.run(["disp"], {name: inputs[name].numpy() for name in names})[0]
        difference = float(np.abs(got - expected).max()) if got.shape == expected.shape else np.inf
        per_seed.append({"seed": seed, "batch": batch, "max_abs_diff": difference})
    worst = max(record["max_abs_diff"] for record in per_seed)
    return {
        "max_abs_diff": worst,
        "per_seed": per_seed,
        "tolerance": TOLERANCE,
        "passed": worst <= TOLERANCE,
    }


def export_onnx(
    folder,
    out,
    mode: str = "multi",
    height: int | None = None,
    width: int | None = None,
    *,
    batch: int | None = None,
    check: bool = True,
    seeds=CHECK_SEEDS,
) -> dict:
    """Exports the network of ``mode`` (MODES) of the weights folder
    ``folder`` to the ONNX file ``out`` at ``height`` x ``width`` (default:
    the folder's trained size) and, with ``check``, compares it with torch
    (:func:`check_onnx`, under the result's ``"check"``).

    ValueError for a missing extra, a bad mode or size, or a folder without
    the mode's network; FileNotFoundError for a missing folder. The check's
    verdict is the caller's to act on (``result["check"]["passed"]``).
    """
    require_extras()
    check_mode(mode)
    if batch is not None and (isinstance(batch, bool) or not isinstance(batch, int) or batch < 1):
        raise ValueError(f"--batch must be an int >= 1 (or None: dynamic), got {batch!r}")
    if height is not None or width is not None:
        check_size(MIN_SIZE if height is None else height, MIN_SIZE if width is None else width)
    start = time.perf_counter()
    try:
        nets = load_networks(folder, "cpu")
    except (AttributeError, KeyError, TypeError) as error:  # an opt.json another program wrote
        raise ValueError(
            f"cannot build the networks that '{folder}' describes (is its opt.json this "
            f"project's?): {type(error).__name__}: {error}"
        ) from error
    graph_of(nets, mode, folder)  # the folder's recipe fits the mode, before exporting
    height = nets.height if height is None else height
    height, width = check_size(height, nets.width if width is None else width)
    result = export_graph(nets, mode, out, height, width, batch)
    result.update(folder=str(folder), out=str(out), export_seconds=time.perf_counter() - start)
    if check:
        result["check"] = check_onnx(out, nets, mode, seeds)
    return result
