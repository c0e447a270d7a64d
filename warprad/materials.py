"""Reflectance and emission per patch: the face's, or its texture averaged over the patch."""

import numpy as np

from .patches import Patches, corner_attribute
from .scene import Scene
from .usd_in import MAX_RHO
from .usd_textures import patch_means


def patch_materials(scene: Scene, patches: Patches):
    """Per-patch rho and E: the face's, or the mean of its texture over the patch."""
    rho = scene.face_rho[patches.face]
    emission = scene.face_emission[patches.face]
    if scene.textures and scene.triangle_uv is not None:  # without UVs no texture is read (as with NaN UVs)
        uv = corner_attribute(patches, scene.triangle_uv)
        for kind, faces, texture in scene.textures:
            sel = np.flatnonzero(np.isin(patches.face, faces) & np.all(np.isfinite(uv), axis=(1, 2)))
            values = patch_means(texture, uv[sel])
            if kind == "rho":
                rho[sel] = np.clip(values, 0.0, MAX_RHO)
            else:
                emission[sel] = np.maximum(values, 0.0)
    return rho, emission
