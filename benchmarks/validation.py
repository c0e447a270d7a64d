"""Per-face comparison of a bake with the Mitsuba 3 reference in benchmarks/data.

The reference (made by tools/mitsuba_reference.py) maps each Mesh prim path
to one ``[[R, G, B] mean, [R, G, B] standard error]`` per USD face: the face's
area-mean outgoing radiance. The error per face and channel is
(warprad - Mitsuba) / Mitsuba, the denominator being at least ``FLOOR`` x the
face's mean over its channels so that a near-zero channel (the blue of the red
wall) does not turn a tiny absolute error into a large relative one. Emitting
faces are left out: they would pass trivially and dilute the RMS.
"""

import json
from pathlib import Path

import numpy as np

FLOOR = 0.1
# The Cornell grid (usd_scenes/cornell_grid.usda) rendered by Mitsuba 3 (tools/mitsuba_reference.py).
MITSUBA_REFERENCE = Path(__file__).resolve().parent / "data" / "cornell_grid_mitsuba.json"


def load_reference(path) -> dict:
    return json.loads(Path(path).read_text())


def per_face(result, reference):
    """(names, warprad (F, 3), Mitsuba mean (F, 3), Mitsuba stderr (F, 3), emitting (F,)) in reference order."""
    names, ours, mean, se, emitting = [], [], [], [], []
    meshes = {m.prim_path: m for m in result.scene.meshes}
    for prim_path, faces in reference["faces"].items():
        mesh = meshes[prim_path]
        if mesh.face_count != len(faces):
            raise ValueError(f"{prim_path}: {mesh.face_count} faces baked, {len(faces)} in the reference")
        span = slice(mesh.first_face, mesh.first_face + mesh.face_count)
        ours.append(result.face_radiosity[span])
        emitting.append(np.any(result.scene.face_emission[span] > 0, axis=1))
        names += [f"{prim_path}[{i}]" for i in range(len(faces))]
        mean += [f[0] for f in faces]
        se += [f[1] for f in faces]
    return names, np.concatenate(ours), np.array(mean), np.array(se), np.concatenate(emitting)


def relative_errors(result, reference):
    """(names of the non-emitting faces, (F, 3) relative errors)."""
    names, ours, mean, _, emitting = per_face(result, reference)
    denominator = np.maximum(mean, FLOOR * mean.mean(axis=1, keepdims=True))
    rel = (ours - mean) / denominator
    return [n for n, e in zip(names, emitting) if not e], rel[~emitting]


def rms_and_max(rel) -> tuple[float, float]:
    return float(np.sqrt(np.mean(rel**2))), float(np.abs(rel).max())
