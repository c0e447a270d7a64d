"""Adaptive refinement's criterion: faces with a patch-to-neighbour step above threshold x level."""

import numpy as np

from warprad.patches import Patches
from warprad.refine import faces_to_refine


def strip_of_patches(values):
    """Patches in a row, patch k sharing an edge with k + 1, patch k on face k."""
    n = len(values)
    vertices = np.array([(x, y, 0.0) for x in range(n + 1) for y in (0, 1)])
    corners = np.array([(2 * k, 2 * k + 2, 2 * k + 1) for k in range(n)])
    zeros = np.zeros(n)
    return Patches(
        vertices,
        corners,
        np.arange(n),
        zeros + 0.5,
        np.tile([0, 0, 1.0], (n, 1)),
        np.full(len(vertices), -1),
        1.0,
        zeros.astype(np.uint32),
    ), np.repeat(np.asarray(values, float)[:, None], 3, axis=1)


def test_a_step_above_the_threshold_marks_the_faces_on_both_sides():
    patches, b = strip_of_patches([1.0, 1.0, 1.0, 0.7, 0.7])
    refine = faces_to_refine(patches, b, np.zeros_like(b), level=1.0, threshold=0.2, face_count=5)
    assert refine.tolist() == [False, False, True, True, False]


def test_a_step_below_the_threshold_marks_nothing():
    patches, b = strip_of_patches([1.0, 1.0, 1.0, 0.85, 0.85])
    assert not faces_to_refine(patches, b, np.zeros_like(b), level=1.0, threshold=0.2, face_count=5).any()


def test_emitters_do_not_count_as_a_step():
    patches, b = strip_of_patches([1.0, 1.0, 5.0, 1.0, 1.0])
    emission = np.zeros_like(b)
    emission[2] = 4.0
    assert not faces_to_refine(patches, b, emission, level=1.0, threshold=0.2, face_count=5).any()
