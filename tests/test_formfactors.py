"""Form-factor estimator: analytic values, reciprocity, row sums, determinism."""

import numpy as np
import pytest
import warp as wp
from conftest import author_stage, box_faces, parallel_rectangles_ff, perpendicular_rectangles_ff

import warprad
from warprad.authoring import furnace_stage, glowing_wall_stage
from warprad.raytrace import PatchGeometry, RayScene, front_hit_distance


def face_form_factors(result):
    """Face-to-face F_IJ and the faces' visible areas."""
    from warprad.result import visible_area

    p = result.patches
    area = np.bincount(p.face, weights=visible_area(p, result.form_factors), minlength=result.scene.face_count)
    return result.face_form_factors().toarray(), area


@pytest.fixture(scope="module")
def cube_result(tmp_path_factory):
    path = tmp_path_factory.mktemp("cube") / "cube.usda"
    faces = [q for wall in box_faces() for q in wall]
    author_stage(path, [{"name": "Cube", "faces": faces, "diffuse": (0.5,) * 3, "emissive": (1, 1, 1)}])
    return warprad.bake(path)


def test_closed_cube_rows_sum_to_one(cube_result):
    sums = cube_result.form_factors.row_sums()
    assert np.all(sums <= 1.0 + 1e-6)
    assert np.mean(sums) > 1.0 - 1e-4  # what leaks through seams is negligible
    assert np.all(cube_result.form_factors.values > 0)


def test_cube_face_factors_match_analytic(cube_result):
    """The worst of the 30 face-to-face factors read 0.13-0.18 % over seeds 0-4 (tools/measure_spreads.py)."""
    F, _ = face_form_factors(cube_result)
    assert np.allclose(np.diag(F), 0.0)
    opposite = {0: 1, 1: 0, 2: 3, 3: 2, 4: 5, 5: 4}
    for i in range(6):
        for j in range(6):
            if i == j:
                continue
            exact = parallel_rectangles_ff(1, 1, 1) if opposite[i] == j else perpendicular_rectangles_ff(1, 1, 1)
            assert F[i, j] == pytest.approx(exact, rel=0.0036), (i, j)


def test_reciprocity_within_estimator_error(tmp_path):
    # Faces of very different sizes: a 4 x 4 grid floor under a unit box's other walls.
    walls = box_faces(n=1)
    walls[2] = box_faces(n=4)[2]
    path = author_stage(
        tmp_path / "mixed.usda", [{"name": "Box", "faces": [q for w in walls for q in w], "diffuse": (0.5,) * 3}]
    )
    result = warprad.bake(path, trace_without_light=True)  # nothing emits: the view factors are the subject
    F, area = face_form_factors(result)
    flow = area[:, None] * F
    big = flow > 0.002 * area.max()
    assert big.sum() >= 40  # the floor's 16 faces against the 5 walls, both ways: not an empty matrix
    np.testing.assert_allclose(flow[big], flow.T[big], rtol=0.03)


def test_same_seed_same_factors_other_seed_other_factors(two_squares):
    a = warprad.bake(two_squares, seed=3).form_factors
    b = warprad.bake(two_squares, seed=3).form_factors
    c = warprad.bake(two_squares, seed=4).form_factors
    assert np.array_equal(a.indptr, b.indptr) and np.array_equal(a.indices, b.indices)
    assert np.array_equal(a.values, b.values)
    assert not (np.array_equal(a.indptr, c.indptr) and np.array_equal(a.values, c.values))


def test_converges_to_analytic_as_rays_grow(two_squares):
    exact = parallel_rectangles_ff(1, 1, 1)
    errors = []
    for rays in (16, 256, 4096):
        r = warprad.bake(two_squares, rays_per_patch=rays, patch_size_rel=1 / 8)
        receiver = r.patches.face == 0
        F = (r.form_factors.row_sums()[receiver] * r.patches.area[receiver]).sum() / r.patches.area[receiver].sum()
        errors.append(abs(F - exact))
    assert errors[2] < errors[0] and errors[2] < 1e-3


def test_sparse_storage_only_holds_pairs_that_exchange_light(two_squares):
    r = warprad.bake(two_squares)
    ff, p = r.form_factors, r.patches
    rows = np.repeat(np.arange(ff.count), np.diff(ff.indptr))
    # Two coplanar-free squares: links only go between the two faces, never within one.
    assert np.all(p.face[rows] != p.face[ff.indices])
    assert ff.nnz < ff.count * ff.rays_per_patch


def test_link_threshold_change_of_b_stays_within_the_reported_bound(tmp_path):
    """One glowing wall (E = 1) in a grey box: dropping links moves B by no more than the bound says."""
    path = glowing_wall_stage(tmp_path / "box.usda", 0.5, n=2)
    full = warprad.bake(path, rays_per_patch=256, refine_threshold=None)
    cut = warprad.bake(path, rays_per_patch=256, refine_threshold=None, link_threshold=1.5 / 256)  # single-ray links go
    change = np.abs(cut.patch_radiosity - full.patch_radiosity).max() / np.abs(full.patch_radiosity).max()
    bound = cut.summary["link_threshold_error_bound"]
    dropped = cut.form_factors.dropped
    print(
        f"links {full.form_factors.nnz} -> {cut.form_factors.nnz}, max dropped row mass {dropped.max():.3f}, "
        f"change {change:.4f} <= bound {bound:.4f}"
    )
    assert cut.form_factors.nnz < 0.8 * full.form_factors.nnz and dropped.max() > 0
    assert 0 < change <= bound <= 12 * change  # tight to a factor: 8.7-8.9 over seeds 0-4 (tools/measure_spreads.py)
    np.testing.assert_allclose(cut.form_factors.row_sums() + dropped, full.form_factors.row_sums(), atol=1e-5)
    assert cut.summary["energy"]["dropped"] > 0  # booked apart (it also breaks reciprocity: the imbalance grows)
    assert full.summary["link_threshold_error_bound"] == 0.0


def test_link_threshold_bound_is_nearly_reached_in_a_furnace(tmp_path):
    """A furnace (rho = 0.9, E = 1 everywhere) loses about the same row mass d everywhere, and there the bound
    rho d_max / (1 - q) is nearly what B loses, rho d / (1 - rho (1 - d)): it read 2.5-2.7x the change over seeds
    0-4, so a bound a third of the right one fails."""
    path = furnace_stage(tmp_path / "furnace.usda", 0.9)
    full = warprad.bake(path, rays_per_patch=256, refine_threshold=None)
    cut = warprad.bake(path, rays_per_patch=256, refine_threshold=None, link_threshold=1.5 / 256)
    change = np.abs(cut.patch_radiosity - full.patch_radiosity).max() / np.abs(full.patch_radiosity).max()
    bound = cut.summary["link_threshold_error_bound"]
    print(f"change {change:.4f} <= bound {bound:.4f} ({bound / change:.2f}x)")
    assert 0 < change <= bound <= 4 * change


@pytest.mark.parametrize("block_links", [1, 5, 7, 1 << 20])
def test_row_sums_with_empty_rows_match_float64_sums(monkeypatch, block_links):
    """Rows with no links (first, inner, last) sum to 0; the others match a float64 sum of their values,
    whatever blocks of rows the sums are taken in (a block of 1 link still holds a whole row)."""
    from warprad import sparse
    from warprad.sparse import FormFactors

    monkeypatch.setattr(sparse, "ROW_SUM_BLOCK_LINKS", block_links)
    rng = np.random.default_rng(3)
    counts = rng.integers(0, 6, 400)
    counts[[0, 1, 200, 201, 398, 399]] = 0
    indptr = np.concatenate([[0], np.cumsum(counts)])
    values = rng.random(indptr[-1]).astype(np.float32)
    ff = FormFactors(indptr, np.zeros(len(values), np.int32), values, None, None, rays_per_patch=1, rays_cast=0)
    expected = [values[a:b].astype(np.float64).sum() for a, b in zip(indptr[:-1], indptr[1:])]
    np.testing.assert_array_equal(ff.row_sums(), expected)


@wp.kernel
def _front_hits(
    geo: PatchGeometry,
    origins: wp.array(dtype=wp.vec3),
    directions: wp.array(dtype=wp.vec3),
    hits: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    hit, distance = front_hit_distance(geo, origins[i], directions[i])
    hits[i] = hit


def _aimed_hits(patches, offset_rel):
    """The patch front_hit finds from just in front of each patch's centroid, looking back at it."""
    rs = RayScene(patches, "cpu")
    centroid = patches.vertices[patches.corners].mean(axis=1) - rs.centre
    as_vec3 = lambda a: wp.array(np.asarray(a, dtype=np.float32), dtype=wp.vec3)  # noqa: E731
    hits = wp.zeros(patches.count, dtype=wp.int32)
    origins = as_vec3(centroid + patches.normal * offset_rel * rs.diagonal)
    wp.launch(_front_hits, dim=patches.count, inputs=[rs.geometry, origins, as_vec3(-patches.normal)], outputs=[hits])
    return hits.numpy(), rs


@pytest.mark.parametrize("refine, size_rel", [(False, 1 / 24), (True, 1 / 24), (False, 2.0)])
def test_ray_surface_hits_the_patch_under_every_centroid(refine, size_rel):
    """Rays trace the source triangles; the hit's barycentrics must name the patch itself, for every k."""
    from warprad.cli import DEFAULT_STAGE
    from warprad.patches import make_patches
    from warprad.usd_in import read_scene

    scene = read_scene(DEFAULT_STAGE)
    factor = np.random.default_rng(3).integers(1, 4, scene.face_count) if refine else None
    patches = make_patches(scene, size_rel * scene.diagonal(), face_refinement=factor)
    hits, rs = _aimed_hits(patches, 1e-4)
    assert len(rs.points) // 3 < patches.count or size_rel > 1
    np.testing.assert_array_equal(hits, np.arange(patches.count))


def test_ray_surface_gives_double_sided_backs_their_twins(tmp_path):
    from pxr import Usd, UsdGeom

    from warprad.patches import make_patches
    from warprad.usd_in import read_scene

    ring = [(np.cos(2 * np.pi * k / 64), np.sin(2 * np.pi * k / 64), 0.0) for k in range(64)]  # remeshed by the lattice
    quad = [(-1, -1, 2), (1, -1, 2), (1, 1, 2), (-1, 1, 2)]  # gridded
    path = author_stage(
        tmp_path / "sheets.usda", [{"name": "Disk", "faces": [ring]}, {"name": "Sheet", "faces": [quad]}]
    )
    stage = Usd.Stage.Open(str(path))
    for name in ("Disk", "Sheet"):
        UsdGeom.Mesh(stage.GetPrimAtPath(f"/World/{name}")).CreateDoubleSidedAttr(True)
    stage.Save()
    patches = make_patches(read_scene(path), 0.2)
    assert (patches.twin >= 0).all() and set(patches.ray_subdivisions) == {
        1,
        15,
    }  # the disk's lattice, the sheet's grid
    hits, _ = _aimed_hits(patches, 1e-4)
    np.testing.assert_array_equal(hits, np.arange(patches.count))  # backs (the second half) included
