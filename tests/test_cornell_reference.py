"""warprad at default settings against an independent reference: Mitsuba 3 path tracing.

benchmarks/data/cornell_grid_mitsuba.json holds the per-face mean outgoing radiance
of usd_scenes/cornell_grid.usda (the measured Cornell box, walls cut into 4 x 4
grids of faces) and its standard error (under 0.3 % per face and channel), made
by tools/mitsuba_reference.py; these tests need no Mitsuba. Regenerate both with

    python tools/make_cornell_grid.py && python tools/mitsuba_reference.py

The error per face and channel is defined in benchmarks.validation (a 10 %
floor on the denominator touches only the blue of the red wall and of the tall
block's side facing it; emitting faces are left out).
Targets: RMS over faces and channels <= 0.5 %, max <= 2.5 % (issue 3 asked for 1 % and 3 %).
"""

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

import warprad
from benchmarks.validation import per_face, relative_errors, rms_and_max

ROOT = Path(__file__).resolve().parent.parent
SCENE = ROOT / "usd_scenes" / "cornell_grid.usda"
REFERENCE = ROOT / "benchmarks" / "data" / "cornell_grid_mitsuba.json"
RMS_TARGET, MAX_TARGET = 0.005, 0.025  # within issue 3's 1 % and 3 %: below twice the spread over seeds
# Measured at defaults (Sobol samples, MIS for the light, adaptive refinement of 10 faces),
# seeds 0-4: RMS 0.23-0.30 %, max 0.77-1.35 % (tools/measure_spreads.py). A cosine-sampling bias of
# 1 % reads 0.54 % / 2.08 %: the RMS target fails it. Without refinement the short block's face
# ShortBlock[2] reads up to +2.4 % at seed 0 (+2.5 to +4.1 % with the earlier Kronecker
# sampler): constant patches across its contact shadow.


@pytest.fixture(scope="module")
def reference():
    if not REFERENCE.exists():
        pytest.skip(f"{REFERENCE.relative_to(ROOT)} is missing (make it with tools/mitsuba_reference.py)")
    return json.loads(REFERENCE.read_text())


@pytest.fixture(scope="module")
def baked():
    return warprad.bake(SCENE)


def report(names, rel, worst=8):
    rms, peak = rms_and_max(rel)
    order = np.argsort(-np.abs(rel).max(axis=1))[:worst]
    lines = [f"RMS {100 * rms:.2f} %, max {100 * peak:.2f} % over {rel.shape[0]} faces x 3 channels; worst faces:"]
    lines += [f"  {names[i]:28s} {np.array2string(100 * rel[i], precision=2, suppress_small=True)} %" for i in order]
    return rms, peak, "\n".join(lines)


def test_reference_matches_the_scene_and_is_precise(reference, baked):
    assert reference["metadata"]["usd_sha256"] == hashlib.sha256(SCENE.read_bytes()).hexdigest(), (
        "usd_scenes/cornell_grid.usda changed since the reference was made: rerun tools/mitsuba_reference.py"
    )
    names, _, mean, se, _ = per_face(baked, reference)
    assert len(names) == baked.scene.face_count
    assert np.all(mean > 0)
    assert np.max(se / mean) <= 0.003


def test_warprad_matches_mitsuba_per_face(reference, baked):
    names, rel = relative_errors(baked, reference)
    rms, peak, text = report(names, rel)
    print(text)
    assert rms <= RMS_TARGET and peak <= MAX_TARGET, text
    assert baked.summary["refined_faces"] > 0


def test_refinement_is_what_brings_the_contact_faces_in(reference, baked):
    """Without the refinement pass the faces beside the short block's contact read high."""
    unrefined = warprad.bake(SCENE, refine_threshold=None)
    names, rel = relative_errors(unrefined, reference)
    _, refined_rel = relative_errors(baked, reference)
    worst = int(np.argmax(np.abs(rel).max(axis=1)))
    print(f"unrefined worst {names[worst]} {np.array2string(100 * rel[worst], precision=2)} %")
    assert np.abs(rel).max() > np.abs(refined_rel).max() + 0.005
    assert unrefined.summary["refined_faces"] == 0 and unrefined.patches.count < baked.patches.count
