"""Camera intrinsics as ManyDepth's normalised JSON: a list of three lists
of three numbers, ``[[fx/W, 0, cx/W], [0, fy/H, cy/H], [0, 0, 1]]`` (as its
``assets/test_sequence_intrinsics.json``), read by ``mfdgeo-predict
--intrinsics_json_path`` and by ``--dataset folder``. Normalised intrinsics
fit the frames at any size: the first row scales with the width, the second
with the height."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def read_intrinsics(path) -> np.ndarray:
    """The normalised 3 x 3 intrinsics of a JSON file (a list of 3 lists of
    3 numbers); ValueError saying what is wrong with it."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"no such file '{path}'")
    try:
        K = np.array(json.loads(path.read_text(encoding="utf-8")), dtype=np.float64)
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"'{path}' is not JSON: {error}") from error
    except OSError as error:  # e.g. no permission to read it
        raise ValueError(f"cannot read '{path}': {error}") from error
    except (TypeError, ValueError) as error:
        raise ValueError(f"'{path}' must hold a 3x3 list of lists of numbers") from error
    if K.shape != (3, 3):
        raise ValueError(f"'{path}' must hold a 3x3 list of lists, got shape {list(K.shape)}")
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(  # a list's repr: numpy prints a matrix over three lines
            f"'{path}': fx and fy must be positive and every entry finite, got {K.tolist()}"
        )
    if not np.allclose(K[2], (0.0, 0.0, 1.0)):
        raise ValueError(f"'{path}': the last row must be [0, 0, 1], got {K[2].tolist()}")
    if abs(K[0, 2]) > 2 or abs(K[1, 2]) > 2:
        raise ValueError(
            f"'{path}' looks like intrinsics in pixels (cx = {K[0, 2]:g}, cy = {K[1, 2]:g}): "
            "give them normalised, fx and cx divided by the width, fy and cy by the height"
        )
    return K
