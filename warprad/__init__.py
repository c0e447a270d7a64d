"""warprad: radiosity (diffuse global illumination) for USD stages, on NVIDIA Warp.

``warprad.bake(stage_or_path, **settings)`` runs the pipeline and returns a
:class:`BakeResult`; ``result.write("out.usda", "out.png")`` writes the
non-destructive output layer and the preview.
"""

from importlib.metadata import PackageNotFoundError, version

from .errors import WarpradError
from .settings import BakeSettings

try:
    __version__ = version("warprad")
except PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"


def bake(stage_or_path, settings=None, progress=None, **overrides):
    """Bake a stage (a ``Usd.Stage`` or a path); see :func:`warprad.pipeline.bake`."""
    from .pipeline import bake as _bake

    return _bake(stage_or_path, settings, progress, **overrides)


def __getattr__(name):
    # BakeResult is imported on first use: it brings in Warp, which ``import warprad`` alone does not need.
    if name == "BakeResult":
        from .result import BakeResult

        return BakeResult
    raise AttributeError(f"module 'warprad' has no attribute {name!r}")


__all__ = ["BakeResult", "BakeSettings", "WarpradError", "bake", "__version__"]
