"""ImageNet-initialised encoders: ManyDepth's ``--weights_init pretrained``.

Two checkpoints, read as plain state dicts (``torch.load(weights_only=True)``):

* ``"resnet18"``: torchvision's ``ResNet18_Weights.IMAGENET1K_V1``,
  :data:`RESNET18_URL` (file ``resnet18-f37072fd.pth``). Its keys are
  :class:`~mfdgeo.models.resnet.ResNet18Encoder`'s plus ``fc.*`` (dropped).
  It initialises the pose encoder (``conv1``'s 3-channel weights repeated
  for the two stacked frames and divided by 2, Monodepth2's
  ``resnet_multiimage_input``), a ResNet-18 teacher and the multi-frame
  encoder: as ManyDepth's ``ResnetEncoderMatching``, the layers before the
  cost volume (``conv1``, ``bn1``, ``layer1``) and after it (``layer2`` ..
  ``layer4``) come from the same file; the reduce convolution, the fusion
  block and the decoders stay random.
* ``"hrnet18"``: HRNet-W18 in the key layout that timm's ``hrnet_w18``
  (:data:`HRNET18_URL`, file ``hrnetv2_w18-8cb57bb9.pth``) and the official
  HRNet image-classification release (``hrnetv2_w18_imagenet_pretrained.pth``)
  share (``conv1``/``bn1``/``conv2``/``bn2``, ``layer1``,
  ``transition{1,2,3}``, ``stage{2,3,4}.<m>.branches``/``fuse_layers``; the
  classification head ``incre_modules``, ``downsamp_modules``,
  ``final_layer``, ``classifier`` is dropped). Our module names differ;
  :func:`hrnet_key_map` translates them.

A file comes from an explicit path, else torch's hub cache
(``torch.hub.get_dir()/checkpoints/<file>``, read without network), else a
download into that cache. Every encoder tensor must come from the file
(``num_batches_tracked`` may be absent: old files lack it): a partial or
wrong file is refused with one ValueError naming the missing and mismatched
keys.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from mfdgeo.io import load_tensors

RESNET18_URL = "https://download.pytorch.org/models/resnet18-f37072fd.pth"
HRNET18_URL = (
    "https://github.com/rwightman/pytorch-image-models/releases/download/v0.1-hrnet/"
    "hrnetv2_w18-8cb57bb9.pth"
)
# kind -> (URL, file name in the hub cache, what it is, check_hash for the download)
CHECKPOINTS = {
    "resnet18": (RESNET18_URL, "resnet18-f37072fd.pth", "torchvision's ImageNet resnet18", True),
    "hrnet18": (HRNET18_URL, "hrnetv2_w18-8cb57bb9.pth", "timm's ImageNet hrnet_w18", False),
}
KINDS = tuple(CHECKPOINTS)
_SHOWN = 5  # keys named in an error


def cache_path(kind: str) -> Path:
    """Where torch's hub cache keeps ``kind``'s file."""
    return Path(torch.hub.get_dir()) / "checkpoints" / CHECKPOINTS[_check_kind(kind)][1]


def _check_kind(kind: str) -> str:
    if kind not in CHECKPOINTS:
        raise ValueError(f"argument 'kind' must be one of {KINDS}, got {kind!r}")
    return kind


def _advice(kind: str) -> str:
    url, name, what, _ = CHECKPOINTS[kind]
    also = " (or the official hrnetv2_w18_imagenet_pretrained.pth)" if kind == "hrnet18" else ""
    where = cache_path(kind).parent
    return f"put {name} ({what}, {url}) in {where} or pass --encoder_weights PATH{also}"


def _unwrap(state, source) -> dict:
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{source} is not a state dict of tensors")
    return {k[len("module.") :] if k.startswith("module.") else k: v for k, v in state.items()}


def detect_kind(state: dict) -> str | None:
    """ "hrnet18", "resnet18" or None, from a state dict's keys."""
    if any(k.startswith(("stage2.", "transition1.")) for k in state):
        return "hrnet18"
    if any(k.startswith("layer4.") for k in state):
        return "resnet18"
    return None


def read_checkpoint(path) -> dict:
    """A state dict from ``path`` (either kind); one-line errors naming it."""
    state = load_tensors(
        path,
        "an ImageNet state dict (torchvision's resnet18 or timm's hrnet_w18)",
        f"pass the file {CHECKPOINTS['resnet18'][1]} or {CHECKPOINTS['hrnet18'][1]}",
    )
    return _unwrap(state, path)


def imagenet_state(kind: str, path=None, *, download: bool = True) -> dict:
    """``kind``'s ImageNet state dict: from ``path``, else the hub cache, else
    downloaded into the cache (``download``). ``source`` of the result (the
    file) is :func:`imagenet_source`'s. FileNotFoundError with one line when
    the file is absent and cannot be downloaded."""
    _check_kind(kind)
    url, name, what, check_hash = CHECKPOINTS[kind]
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"--encoder_weights: no file {path} (it should be {what})")
        state = read_checkpoint(path)
        found = detect_kind(state)
        if found not in (kind, None):
            raise ValueError(f"{path} is a {found} checkpoint, {what} was expected")
        return _sourced(state, path)
    cached = cache_path(kind)
    if cached.is_file():
        return _sourced(read_checkpoint(cached), cached)
    if not download:
        raise FileNotFoundError(f"no ImageNet {kind} weights: {_advice(kind)}")
    try:
        state = torch.hub.load_state_dict_from_url(
            url, map_location="cpu", check_hash=check_hash, file_name=name, weights_only=True
        )
    except Exception as error:  # URLError, HTTPError, timeouts, a bad hash ...
        reason = str(getattr(error, "reason", error)) or type(error).__name__
        reason = reason.splitlines()[0]
        raise FileNotFoundError(
            f"cannot download the ImageNet {kind} weights ({reason}): {_advice(kind)}"
        ) from error
    return _sourced(_unwrap(state, url), cached)


class _Sourced(dict):
    source: str = ""


def _sourced(state: dict, source) -> dict:
    out = _Sourced(state)
    out.source = str(source)
    return out


def imagenet_source(state: dict) -> str:
    """The file an :func:`imagenet_state` result came from ("" otherwise)."""
    return getattr(state, "source", "")


# --- key layouts --------------------------------------------------------------


def hrnet_key_map(encoder: nn.Module) -> dict[str, str]:
    """Our HRNet18Encoder's state-dict keys -> timm's / the official release's."""
    prefixes = {"conv1.0.": "conv1.", "conv1.1.": "bn1.", "conv2.0.": "conv2.", "conv2.1.": "bn2."}
    out = {}
    for key in encoder.state_dict():
        theirs = key
        for ours, name in prefixes.items():
            if key.startswith(ours):
                theirs = name + key[len(ours) :]
        parts = key.split(".")
        if parts[0] == "transitions":  # transitions.<s>.<b>.<k>.* -> transition<s+1>.<b>...
            s, b, rest = int(parts[1]), int(parts[2]), parts[3:]
            # Stage s + 2 adds branch s + 1; timm makes a new branch a
            # Sequential of (conv, bn, relu) Sequentials, a changed one flat.
            inner = ["0"] if b == s + 1 else []
            theirs = ".".join([f"transition{s + 1}", str(b), *inner, *rest])
        elif parts[0] == "stages":  # stages.<s>.<m>.{branches,fuse.paths}.* -> stage<s+2>...
            s, m, rest = int(parts[1]), parts[2], parts[3:]
            if rest[:2] == ["fuse", "paths"]:
                rest = ["fuse_layers", *rest[2:]]
            theirs = ".".join([f"stage{s + 2}", m, *rest])
        out[key] = theirs
    return out


def _is_hrnet(encoder: nn.Module) -> bool:
    return hasattr(encoder, "transitions") and hasattr(encoder, "stages")


def _encoder_of(module: nn.Module) -> nn.Module:
    """The ResNet-18 / HRNet-18 encoder of a network (or the encoder itself).
    (Told apart by their modules: the models import this module, not the
    other way round.)"""
    for candidate in (module, getattr(module, "encoder", None)):
        if isinstance(candidate, nn.Module) and hasattr(candidate, "num_ch_enc"):
            if _is_hrnet(candidate) or hasattr(candidate, "layer4"):
                return candidate
    raise TypeError(f"{type(module).__name__} has no ResNet18Encoder / HRNet18Encoder 'encoder'")


def _fmt(keys: list[str]) -> str:
    more = f", ... ({len(keys)} in all)" if len(keys) > _SHOWN else f" ({len(keys)})"
    return ", ".join(keys[:_SHOWN]) + more


def init_from_imagenet(module: nn.Module, state: dict, source: str | None = None) -> list[str]:
    """Copies ``state`` (an ImageNet checkpoint in torchvision's / timm's
    layout) into the encoder of ``module`` (a ResNet18Encoder, an
    HRNet18Encoder or a network with one as ``encoder``), in place (the
    parameters stay the same tensors, on their device). Returns the encoder's
    keys it loaded (module-relative, e.g. ``"encoder.layer1.0.conv1.weight"``).

    Every encoder tensor must be in the file with its shape (``conv1`` of a
    multi-image ResNet: the 3-channel weight, repeated and divided by the
    number of images); else ValueError naming the missing and mismatched keys
    and nothing is copied. ``num_batches_tracked`` may be absent (left as is).
    """
    encoder = _encoder_of(module)
    source = source or imagenet_source(state) or "the checkpoint"
    own = encoder.state_dict()
    if _is_hrnet(encoder):
        names, what = hrnet_key_map(encoder), "timm's / HRNet's hrnet_w18"
    else:
        names, what = {k: k for k in own}, "torchvision's resnet18"
    missing, mismatched, values = [], [], {}
    for key, target in own.items():
        theirs = names[key]
        if theirs not in state:
            if not key.endswith("num_batches_tracked"):
                missing.append(theirs)
            continue
        value = state[theirs]
        n = getattr(encoder, "num_input_images", 1)
        if key == "conv1.weight" and n > 1 and value.dim() == 4 and value.shape[1] == 3:
            value = torch.cat([value] * n, dim=1) / n
        if tuple(value.shape) != tuple(target.shape):
            mismatched.append(f"{theirs} {list(value.shape)} (needs {list(target.shape)})")
            continue
        values[key] = value
    if missing or mismatched:
        problems = []
        if missing:
            problems.append(f"missing {_fmt(missing)}")
        if mismatched:
            problems.append(f"other shapes {_fmt(mismatched)}")
        raise ValueError(
            f"{source} is not a complete ImageNet checkpoint of {what}: {'; '.join(problems)}"
        )
    with torch.no_grad():
        for key, value in values.items():
            own[key].copy_(value.to(own[key].dtype))
    prefix = "" if encoder is module else "encoder."
    return [prefix + key for key in values]
