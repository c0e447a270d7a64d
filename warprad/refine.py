"""Adaptive refinement: which faces a first, cheap pass says are meshed too coarsely.

Constant patches cannot follow a steep change of radiosity, such as the
contact shadow where a block stands on the floor: the face next to it then
reads several percent high against a path tracer, and finer patches
everywhere would cost four times the rays. Instead a pilot bake (an eighth of
the rays) marks every face holding a patch whose radiosity differs from a
patch sharing one of its vertices by more than ``threshold`` x the display
level (the 99th percentile of the brightest channel, as in ``display_scale``);
the final bake subdivides those faces ``factor`` times finer. Emitting patches
are left out of the comparison (their E is not a shading gradient).
"""

import numpy as np

from .patches import Patches


def faces_to_refine(
    patches: Patches, patch_b: np.ndarray, patch_emission: np.ndarray, level: float, threshold: float, face_count: int
) -> np.ndarray:
    """(face_count,) bool: faces with a patch-to-neighbour radiosity step above threshold x level."""
    lit = np.flatnonzero(~np.any(patch_emission > 0, axis=1))
    value = patch_b[lit].max(axis=1)
    lowest = np.full(len(patches.vertices), np.inf)
    highest = np.full(len(patches.vertices), -np.inf)
    for corner in range(3):
        np.minimum.at(lowest, patches.corners[lit, corner], value)
        np.maximum.at(highest, patches.corners[lit, corner], value)
    step = np.where(np.isfinite(lowest), highest - lowest, 0.0)  # across each welded vertex
    steep = step[patches.corners[lit]].max(axis=1) > threshold * level
    refine = np.zeros(face_count, dtype=bool)
    refine[patches.face[lit[steep]]] = True
    return refine
