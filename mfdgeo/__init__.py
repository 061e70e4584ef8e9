"""mfdgeo: fast, differentiable geometry operators for self-supervised
multi-frame depth estimation. The ops are in :mod:`mfdgeo.ops`."""

__version__ = "0.1.0"
