"""Public op API of mfdgeo.

Every op has a C++ kernel (``backend="cpp"``) and a pure-torch reference
(``backend="reference"``, :mod:`mfdgeo.ops.reference`) with the same
signature; ``backend="auto"`` (the default) picks the C++ kernel for CPU
float32/float64 inputs when the extension is available. Importing this
package loads nothing: the kernels are loaded (or JIT-compiled from a source
checkout) on the first call that needs them, or by :func:`backend_info`.
"""

from . import _loader, reference
from ._backend import use_backend
from ._backproject_warp import backproject_warp
from ._checks import COST_VOLUME_RULES
from ._cost_volume import cost_volume, postprocess_cost_volume
from ._loader import BackendInfo
from ._photometric_error import photometric_error
from ._ssim import ssim


def backend_info() -> BackendInfo:
    """Which backend ``backend="auto"`` uses for CPU tensors, and why; loads
    (or builds) the kernels if no call has yet."""
    return _loader.info()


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
    "use_backend",
]
