"""Public op API of mfdgeo.

Every op has a C++ kernel (``backend="cpp"``) and a pure-torch reference
(``backend="reference"``, :mod:`mfdgeo.ops.reference`) with the same
signature; ``backend="auto"`` (the default) picks the C++ kernel for CPU
float32/float64 inputs when the extension is available.
"""

from . import _loader
from ._backproject_warp import backproject_warp
from ._cost_volume import RULES as COST_VOLUME_RULES
from ._cost_volume import cost_volume, postprocess_cost_volume
from ._loader import BackendInfo
from ._ssim import photometric_error, ssim


def backend_info() -> BackendInfo:
    """Which backend ``backend="auto"`` uses for CPU tensors, and why."""
    return _loader.INFO


from . import reference  # noqa: E402  (imports the op modules above)

__all__ = [
    "COST_VOLUME_RULES",
    "BackendInfo",
    "backend_info",
    "backproject_warp",
    "cost_volume",
    "photometric_error",
    "postprocess_cost_volume",
    "reference",
    "ssim",
]
