"""Checkpoints of a run: weights folders in ManyDepth's layout and one resume
file. Every write is atomic (``mfdgeo.io``); every load is
``torch.load(weights_only=True)``; a file that cannot be read raises an error
naming it, and the resume file falls back to the previous one.

A run folder ``log_dir/model_name/`` holds::

    opt.json                     the options (also in each weights folder)
    models/weights_{epoch}/      encoder.pth depth.pth pose_encoder.pth pose.pth
                                 mono_encoder.pth mono_depth.pth opt.json
                                 (adam.pth with --save_optimizer)
                                 checksums.sha256 (``sha256sum -c`` format)
    resume.pt, resume.prev.pt    everything needed to continue exactly
    resume.sha256                the SHA-256s of the resume files written last

``torch.load`` does not verify its archives' checksums, so a file with
flipped bits can load: every file is checked against its SHA-256 first.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import warnings
from pathlib import Path

import numpy as np
import torch

from mfdgeo.engine.networks import Networks, architecture, build_networks
from mfdgeo.engine.recipes import is_multi_frame
from mfdgeo.geometry import AdaptiveDepthRange
from mfdgeo.io import (
    NoSpaceError,
    file_sha256,
    load_tensors,
    save_atomic,
    temporary_path,
    tensor_bytes,
    verify_checksums,
    write_checksums,
    write_text_atomic,
)
from mfdgeo.models import load_manydepth, save_manydepth

# ManyDepth's file pairs: (the network's body, its decoder).
FILES = {
    "depth": ("encoder", "depth"),
    "pose": ("pose_encoder", "pose"),
    "teacher": ("mono_encoder", "mono_depth"),
}
METADATA = ("height", "width", "min_depth_bin", "max_depth_bin")
RESUME, PREVIOUS_RESUME = "resume.pt", "resume.prev.pt"
# The digests of the last resume files written (three: a run killed between
# recording a new file's digest and renaming it still finds both of its files).
RESUME_CHECKSUMS, KEPT_CHECKSUMS = "resume.sha256", 3
# What a resume file holds (Trainer.resume_state); one without them is not one.
RESUME_KEYS = ("models", "optimizer", "scheduler", "epoch", "step", "batch_in_epoch", "rng")
# A run's weights folders under models/: weights_{epoch} (ManyDepth's), and
# weights_step_{step} every --checkpoint_steps.
EPOCH_PREFIX, STEP_PREFIX = "weights_", "weights_step_"


class NonFiniteError(FloatingPointError):
    """A non-finite loss, parameter, optimiser state or validation metric:
    the run stops (--non_finite stop) and its last good checkpoint stays."""


def epoch_weights_name(epoch: int) -> str:
    return f"{EPOCH_PREFIX}{epoch}"


def step_weights_name(step: int) -> str:
    return f"{STEP_PREFIX}{step}"


def numbered_folders(models_dir, prefix: str) -> dict[int, Path]:
    """{number: folder} of ``<prefix><number>`` folders (``weights_3`` for
    EPOCH_PREFIX; ``weights_step_3`` is not an epoch folder)."""
    found = {}
    for path in Path(models_dir).glob(prefix + "*"):
        number = path.name[len(prefix) :]
        if number.isdigit() and path.is_dir():
            found[int(number)] = path
    return found


def last_weights_folder(run_dir) -> Path:
    """The last ``models/weights_{epoch}`` of a run."""
    folders = numbered_folders(Path(run_dir) / "models", EPOCH_PREFIX)
    if not folders:
        raise FileNotFoundError(f"{run_dir} holds no models/weights_{{epoch}} folder")
    return folders[max(folders)]


def read_state(path) -> dict:
    """``torch.load(path, weights_only=True)``; ValueError naming the file,
    what it should hold and how to regenerate it when it is truncated or
    corrupt, FileNotFoundError when absent."""
    path = Path(path)
    if path.name in (RESUME, PREVIOUS_RESUME):
        what = "a resume file written by mfdgeo.cli.train"
        remedy = "rerun the stage without --resume, or restore the file"
    else:
        what = "a state dict of tensors written by mfdgeo.cli.train (or ManyDepth)"
        remedy = "copy the weights folder again or retrain the stage that wrote it"
    return load_tensors(path, what, remedy)


def is_manydepth_network(arch: dict) -> bool:
    """ManyDepth's own structure (no fusion, ResNet-18 teacher, 4 scales):
    its weights are written in ManyDepth's format, readable by ManyDepth."""
    return (
        is_multi_frame(arch.get("recipe"))
        and arch.get("no_fusion", False)
        and arch.get("teacher") == "resnet18"
        and tuple(arch.get("scales", (0, 1, 2, 3))) == (0, 1, 2, 3)
    )


def _split(module: torch.nn.Module) -> tuple[dict, dict]:
    """(body, decoder) state dicts: keys under ``decoder.`` go to the second
    file, without the prefix; ManyDepth splits its networks the same way."""
    body, decoder = {}, {}
    for name, value in module.state_dict().items():
        if name.startswith("decoder."):
            decoder[name[len("decoder.") :]] = value
        else:
            body[name] = value
    return body, decoder


def save_weights(folder, nets: Networks, options: dict, optimizer=None) -> None:
    """Writes ``nets`` to ``folder`` with ManyDepth's file names, the depth
    range and image size in ``encoder.pth`` as ManyDepth stores them, the
    optimiser (when given) as ``adam.pth`` and the options as ``opt.json``."""
    # Written beside the target and renamed when complete: a failed write
    # (a full disk) leaves the folder as it was. Both temporaries are named
    # as mfdgeo.io's, so the next run removes them if this one is killed.
    final = Path(folder)
    folder, old = temporary_path(final), temporary_path(final.with_name(final.name + ".old"))
    for stale in (folder, old):
        shutil.rmtree(stale, ignore_errors=True)
    folder.mkdir(parents=True)
    try:
        try:
            _write_weights(folder, nets, options, optimizer)
        except NoSpaceError as error:  # named by the folder it was for, with all it needs
            needed = sum(tensor_bytes(net.state_dict()) for net in nets.modules().values())
            if optimizer is not None:
                needed += tensor_bytes(optimizer.state_dict())
            raise NoSpaceError(final, needed) from error
        if final.exists():
            os.replace(final, old)
            os.replace(folder, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(folder, final)
    finally:
        if folder.exists():
            shutil.rmtree(folder, ignore_errors=True)


def _write_weights(folder: Path, nets: Networks, options: dict, optimizer) -> None:
    arch = architecture(options)
    meta = {
        "height": nets.height,
        "width": nets.width,
        "min_depth_bin": float(nets.min_depth_bin),
        "max_depth_bin": float(nets.max_depth_bin),
    }
    if is_manydepth_network(arch) and nets.depth is not None:
        save_manydepth(folder, nets.depth, nets.pose, nets.teacher, **meta)
    else:
        for name, net in nets.modules().items():
            body, decoder = _split(net)
            if name == "depth":
                body = {**body, **meta}
            save_atomic(body, folder / f"{FILES[name][0]}.pth")
            save_atomic(decoder, folder / f"{FILES[name][1]}.pth")
    if optimizer is not None:
        save_atomic(optimizer.state_dict(), folder / "adam.pth")
    record = {**options, "format": "manydepth" if is_manydepth_network(arch) else "mfdgeo", **meta}
    write_text_atomic(folder / "opt.json", json.dumps(record, indent=2, default=str))
    write_checksums(folder)


def require_finite_weights(nets: Networks, folder: Path) -> None:
    """ValueError naming the file and the tensor of the first NaN or inf in
    the networks loaded from ``folder``: a damaged or diverged model gives no
    metrics and no depth maps rather than NaN ones."""
    for name, net in nets.modules().items():
        for key, tensor in net.state_dict().items():
            if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
                body, decoder = FILES[name]
                in_decoder = key.startswith("decoder.")
                file = decoder if in_decoder else body
                inner = key[len("decoder.") :] if in_decoder else key
                bad = int((~torch.isfinite(tensor)).sum())
                raise ValueError(
                    f"{folder / (file + '.pth')}: tensor {inner} holds {bad} non-finite "
                    f"value{'s' if bad > 1 else ''} (NaN or inf) of {tensor.numel()}; these "
                    "weights cannot give depth (use an earlier weights folder)"
                )


def _load_pair(net: torch.nn.Module, folder: Path, files: tuple[str, str]) -> dict:
    """Loads a network's body and decoder files into ``net``; returns the
    body file's metadata (METADATA keys it holds)."""
    body = read_state(folder / f"{files[0]}.pth")
    decoder = read_state(folder / f"{files[1]}.pth")
    state = {k: v for k, v in body.items() if k not in METADATA}
    state.update({f"decoder.{k}": v for k, v in decoder.items()})
    try:
        net.load_state_dict(state)
    except RuntimeError as error:
        raise ValueError(
            f"{folder / (files[0] + '.pth')} and {files[1]}.pth do not fit the network "
            f"of {folder / 'opt.json'}: {error}"
        ) from error
    return {k: v for k, v in body.items() if k in METADATA}


def load_networks(folder, device="cpu") -> Networks:
    """The networks of a weights folder, in eval mode: this project's folders
    (read by their ``opt.json``) and ManyDepth's (``mfdgeo.models.load_manydepth``,
    with ManyDepth's matching rules)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"no weights folder {folder}")
    verify_checksums(folder)
    nets = _load_folder(folder)
    require_finite_weights(nets, folder)
    return nets.eval().to(device)


def _load_folder(folder: Path) -> Networks:
    options = {}
    if (folder / "opt.json").is_file():
        try:
            options = json.loads((folder / "opt.json").read_text())
        except json.JSONDecodeError as error:
            raise ValueError(f"cannot read {folder / 'opt.json'}: {error}") from error
    if options.get("format") == "mfdgeo":
        nets = build_networks(options)
        metadata = {}
        for name, net in list(nets.modules().items()):
            files = FILES[name]
            if (folder / f"{files[0]}.pth").is_file():
                metadata[name] = _load_pair(net, folder, files)
            else:
                setattr(nets, name, None)  # e.g. a teacher run has no multi-frame network
        if nets.depth is not None:
            encoder = metadata["depth"]
            nets.min_depth_bin = float(encoder["min_depth_bin"])
            nets.max_depth_bin = float(encoder["max_depth_bin"])
        else:
            nets.min_depth_bin = float(options.get("min_depth_bin", nets.min_depth_bin))
            nets.max_depth_bin = float(options.get("max_depth_bin", nets.max_depth_bin))
        return nets
    try:
        loaded = load_manydepth(folder, compat=options.get("matching", "manydepth") == "manydepth")
    except (ValueError, FileNotFoundError) as error:
        raise type(error)(f"{folder}: {error}") from error
    nets = Networks(
        depth=loaded["depth"],
        pose=loaded["pose"],
        teacher=loaded["teacher"],
        bins=AdaptiveDepthRange(loaded["min_depth_bin"], loaded["max_depth_bin"]),
        height=loaded["height"],
        width=loaded["width"],
        min_depth=options.get("min_depth", 0.1),
        max_depth=options.get("max_depth", 100.0),
        options=options,
    )
    return nets


def _resume_digests(run_dir: Path) -> list[str] | None:
    path = run_dir / RESUME_CHECKSUMS
    if not path.is_file():
        return None  # a run from before the checksums
    return path.read_text().split()


def save_resume(run_dir, state: dict) -> None:
    """Writes the resume file; the one before becomes ``resume.prev.pt``, the
    fallback when the newest cannot be read. The new file's SHA-256 is
    recorded in ``resume.sha256`` before it takes the name."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    kept = _resume_digests(run_dir)
    if kept is None:  # resumed from a run of before the checksums: its file loaded, so keep it
        kept = [file_sha256(run_dir / RESUME)] if (run_dir / RESUME).is_file() else []

    def record(complete: Path) -> None:
        digests = [*kept, file_sha256(complete)][-KEPT_CHECKSUMS:]
        write_text_atomic(run_dir / RESUME_CHECKSUMS, "\n".join(digests) + "\n")

    # The new file is complete before the old one moves: a failed write
    # leaves resume.pt and resume.prev.pt as they were.
    save_atomic(state, run_dir / RESUME, previous=run_dir / PREVIOUS_RESUME, before_rename=record)


def read_resume(path) -> dict:
    """One resume file, checked: its SHA-256 against ``resume.sha256`` (when
    the run recorded one) and the state it must hold. ValueError naming the
    file and what is wrong; FileNotFoundError when absent."""
    path = Path(path)
    digests = _resume_digests(path.parent) if path.is_file() else None
    if digests is not None and file_sha256(path) not in digests:
        raise ValueError(
            f"{path} does not match the checksums in {path.parent / RESUME_CHECKSUMS}: the file "
            "is damaged"
        )
    state = read_state(path)
    missing = [key for key in RESUME_KEYS if not isinstance(state, dict) or key not in state]
    if missing:
        raise ValueError(
            f"{path} is a torch file but not a resume file of mfdgeo.cli.train: it lacks "
            f"{', '.join(missing)}"
        )
    return state


def load_resume(run_dir) -> dict:
    """The newest readable resume file of ``run_dir``; a damaged one is
    named in a warning and the previous one is used. The state's
    ``"loaded_from"`` is the file's name."""
    run_dir = Path(run_dir)
    problems = []
    for name in (RESUME, PREVIOUS_RESUME):
        try:
            return {**read_resume(run_dir / name), "loaded_from": name}
        except FileNotFoundError as error:
            problems.append(str(error))
        except ValueError as error:
            warnings.warn(f"{error}; falling back to the previous resume file", stacklevel=2)
            problems.append(str(error))
    raise FileNotFoundError(
        f"--resume: no readable resume file in {run_dir}: " + "; ".join(problems)
    )


def set_aside_damaged(run_dir) -> Path | None:
    """Renames a damaged ``resume.pt`` to ``resume.pt.damaged`` once the
    previous file has been loaded in its place, so that the next save does not
    push the good previous file out for it; returns the new name."""
    run_dir = Path(run_dir)
    if not (run_dir / RESUME).is_file():
        return None
    target = run_dir / (RESUME + ".damaged")
    os.replace(run_dir / RESUME, target)
    return target


# --- the random state of a run ------------------------------------------------


def capture_rng(generator: torch.Generator, sampler_seed: int) -> dict:
    """torch's, numpy's and Python's global RNG states and the step's own
    generator (matching augmentation, automask noise), as plain values
    (weights-only loads take no numpy arrays). The data order and the
    augmentation draws are functions of (seed, epoch, index), so loader
    workers carry no state of their own."""
    name, keys, pos, has_gauss, gauss = np.random.get_state()
    version, internal, py_gauss = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "generator": generator.get_state(),
        "numpy": [name, keys.tolist(), int(pos), int(has_gauss), float(gauss)],
        "python": [version, list(internal), py_gauss],
        "sampler_seed": sampler_seed,
    }


def restore_rng(state: dict, generator: torch.Generator) -> None:
    """Puts back what :func:`capture_rng` captured."""
    torch.set_rng_state(state["torch"])
    generator.set_state(state["generator"])
    name, keys, pos, has_gauss, gauss = state["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, gauss))
    version, internal, py_gauss = state["python"]
    random.setstate((version, tuple(internal), py_gauss))
