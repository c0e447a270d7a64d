"""warprad: radiosity (diffuse global illumination) for USD stages, on NVIDIA Warp.

``warprad.bake(stage_or_path, **settings)`` runs the pipeline and returns a
:class:`~warprad.pipeline.BakeResult`; ``result.write("out.usda", "out.png")``
writes the non-destructive output layer and the preview.
"""

__version__ = "0.1.0"

from .errors import WarpradError  # noqa: E402
from .settings import BakeSettings  # noqa: E402


def bake(stage_or_path, settings=None, progress=None, **overrides):
    from .pipeline import bake as _bake

    return _bake(stage_or_path, settings, progress, **overrides)


__all__ = ["BakeSettings", "WarpradError", "bake", "__version__"]
