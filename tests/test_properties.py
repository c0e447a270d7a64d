"""Invariants over random rooms, blocks and planes (property-based)."""

import tempfile
from pathlib import Path

import numpy as np
from conftest import author_stage, box_faces
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_formfactors import face_form_factors

import warprad

FAST = {"patch_size_rel": 1 / 6, "rays_per_patch": 128, "tolerance": 1e-8}


def scaled_box(size, offset, inward):
    return [[tuple(np.asarray(p) * size + offset) for p in q] for wall in box_faces(inward=inward) for q in wall]


@st.composite
def scenes(draw):
    room = np.array([draw(st.floats(0.5, 3.0)) for _ in range(3)])
    closed = draw(st.booleans())
    meshes = []
    if closed:
        meshes.append(
            {"name": "Room", "faces": scaled_box(room, (0, 0, 0), True), "diffuse": (draw(st.floats(0.0, 0.95)),) * 3}
        )
    else:
        floor = [(0, 0, 0), (room[0], 0, 0), (room[0], room[1], 0), (0, room[1], 0)]
        meshes.append({"name": "Floor", "faces": [floor], "diffuse": (draw(st.floats(0.0, 0.95)),) * 3})
    block = room * np.array([draw(st.floats(0.1, 0.4)) for _ in range(3)])
    at = (room - block) * np.array([draw(st.floats(0.05, 0.95)), draw(st.floats(0.05, 0.95)), 0.0])
    rgb = tuple(draw(st.floats(0.0, 0.95)) for _ in range(3))
    meshes.append({"name": "Block", "faces": scaled_box(block, at, False), "diffuse": rgb})
    cx, cy = draw(st.floats(0.3, 0.7)), draw(st.floats(0.3, 0.7))
    hx, hy = room[0] * draw(st.floats(0.1, 0.25)), room[1] * draw(st.floats(0.1, 0.25))
    lx, ly, z = room[0] * cx, room[1] * cy, room[2] * 0.98
    light = [(lx - hx, ly - hy, z), (lx - hx, ly + hy, z), (lx + hx, ly + hy, z), (lx + hx, ly - hy, z)]  # faces -z
    meshes.append(
        {"name": "Light", "faces": [light], "diffuse": (0.0,) * 3, "emissive": (draw(st.floats(0.5, 20)),) * 3}
    )
    return meshes, closed


def bake(meshes, name="s.usda", **extra):
    with tempfile.TemporaryDirectory() as folder:
        path = author_stage(Path(folder) / name, meshes)
        return warprad.bake(path, **FAST, **extra)


def imbalance_sigma(r):
    """Standard error of the power imbalance sum_j rho_j (shot_j - gathered_j), counted as
    independent Monte Carlo (an upper bound for the low-discrepancy rays)."""
    ff, p, b = r.form_factors, r.patches, r.patch_radiosity
    n = ff.rays_per_patch
    rows = np.repeat(np.arange(ff.count), np.diff(ff.indptr))
    rho = r.scene.face_rho[p.face]
    gathered = np.stack(
        [np.bincount(rows, weights=ff.values * b[ff.indices, c], minlength=ff.count) for c in range(3)], 1
    )
    gathered_sq = np.stack(
        [np.bincount(rows, weights=ff.values * b[ff.indices, c] ** 2, minlength=ff.count) for c in range(3)], 1
    )
    var_gather = (np.pi * p.area[:, None]) ** 2 * np.maximum(gathered_sq - gathered**2, 0) / n
    shot = (np.pi * p.area[rows, None] * b[rows]) ** 2 * (ff.values * (1 - ff.values))[:, None] / n
    var_shoot = np.stack([np.bincount(ff.indices, weights=shot[:, c], minlength=ff.count) for c in range(3)], 1)
    return float(np.sqrt((rho**2 * (var_gather + var_shoot)).sum()))


def one_ray_power(r):
    """Reflected power of one ray from the brightest patch: the imbalance's floor.

    Where rays from an emitter never hit a small receiver its variance estimate is
    zero, but that receiver's direct light (MIS, warprad.direct) still finds it.
    """
    p = r.patches
    rho = r.scene.face_rho[p.face].max()
    return float(rho * np.pi * (p.area[:, None] * r.patch_radiosity).max() / r.form_factors.rays_per_patch)


PROPERTY = settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@PROPERTY
@given(scenes())
def test_rows_reciprocity_energy_and_b_at_least_e(scene):
    meshes, closed = scene
    r = bake(meshes)
    ff = r.form_factors
    sums = ff.row_sums()
    assert np.all(sums <= 1 + 1e-6)
    assert not np.any(
        ff.indices == np.repeat(np.arange(ff.count), np.diff(ff.indptr))
    )  # a flat patch never sees itself
    seen = (r.patches.area > 0) & (ff.covered < 1)  # patches with a visible part account for every ray from it
    np.testing.assert_allclose((sums + ff.escaped + ff.blocked)[seen], 1.0, atol=1e-6)
    if closed:  # only the bottoms of blocks resting on the floor see out, and they carry no light
        assert r.summary["energy"]["escaped"] <= 1e-3 * r.summary["energy"]["emitted"]
    F, area = face_form_factors(r)
    rays = np.bincount(r.patches.face, minlength=len(area)) * ff.rays_per_patch
    flow = area[:, None] * F
    # Poisson with at least one count: a pair one side never hit still has a ray's worth of spread.
    per_ray = 1.0 / np.maximum(rays, 1)[:, None]
    sigma = area[:, None] * np.sqrt(np.maximum(F, per_ray) * per_ray)
    assert np.all(np.abs(flow - flow.T) <= 5 * (sigma + sigma.T) + 1e-9 * area.max())
    energy = r.summary["energy"]
    assert (
        abs(energy["relative_imbalance"]) * energy["emitted"]
        <= 5 * imbalance_sigma(r) + 3 * one_ray_power(r) + 1e-9 * energy["emitted"]
    )
    emission = r.scene.face_emission[r.patches.face]
    assert np.all(r.patch_radiosity >= emission - 1e-9)


@PROPERTY
@given(scenes(), st.integers(0, 2**31 - 1))
def test_same_seed_is_bit_identical_and_mesh_order_does_not_matter(scene, seed):
    meshes, _ = scene
    a = bake(meshes, seed=seed)
    b = bake(meshes, seed=seed)
    assert np.array_equal(a.form_factors.values, b.form_factors.values)
    assert np.array_equal(a.patch_radiosity, b.patch_radiosity)
    c = bake(meshes[::-1], seed=seed)
    by_name = lambda r: {
        m.prim_path: r.face_radiosity[m.first_face : m.first_face + m.face_count] for m in r.scene.meshes
    }  # noqa: E731
    forward, backward = by_name(a), by_name(c)
    scale = a.face_radiosity.max()
    for name in forward:
        np.testing.assert_allclose(backward[name], forward[name], atol=1e-5 * scale)
