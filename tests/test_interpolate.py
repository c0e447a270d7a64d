"""Face values and the Cohen-Greenberg vertex rule."""

import numpy as np
import pytest

from warprad.interpolate import face_values, vertex_radiosity


def quad_grid(n):
    xs = np.arange(n + 1, dtype=float)
    vertices = np.array([(x, y, 0.0) for y in xs for x in xs])
    vid = lambda i, j: j * (n + 1) + i  # noqa: E731
    corners = np.array(
        [(vid(i, j), vid(i + 1, j), vid(i + 1, j + 1), vid(i, j + 1)) for j in range(n) for i in range(n)]
    )
    return vertices, corners, vid


def test_cohen_greenberg_on_a_3x3_grid():
    vertices, corners, vid = quad_grid(3)
    b = 10.0 + 0.3 * np.arange(9.0)[:, None] ** 1.5  # patch (i, j) is index j * 3 + i; stays positive
    patch = lambda i, j: b[j * 3 + i, 0]  # noqa: E731
    v = vertex_radiosity(corners, vertices, b)[:, 0]
    # interior vertex (1, 1): mean of the four patches around it
    assert np.isclose(v[vid(1, 1)], np.mean([patch(0, 0), patch(1, 0), patch(0, 1), patch(1, 1)]))
    # edge vertex (1, 0): B_b = B_1 + B_2 - B_e with e = interior vertex (1, 1)
    assert np.isclose(v[vid(1, 0)], patch(0, 0) + patch(1, 0) - v[vid(1, 1)])
    # corner vertex (0, 0): 2 B_1 - B_e with e the interior vertex (1, 1)
    assert np.isclose(v[vid(0, 0)], 2 * patch(0, 0) - v[vid(1, 1)])


def test_linear_field_is_reproduced_on_a_grid():
    vertices, corners, _ = quad_grid(4)
    centroids = vertices[corners].mean(axis=1)
    field = lambda p: 1.0 + 0.3 * p[:, 0] + 0.2 * p[:, 1]  # noqa: E731
    v = vertex_radiosity(corners, vertices, field(centroids)[:, None])[:, 0]
    np.testing.assert_allclose(v, field(vertices), rtol=1e-12)


def test_extrapolation_never_goes_negative():
    vertices, corners, _ = quad_grid(3)
    b = np.zeros((9, 1))
    b[4] = 10.0  # a bright centre patch drives the extrapolated corners below zero
    assert vertex_radiosity(corners, vertices, b).min() >= 0.0


def test_face_value_is_the_area_weighted_mean():
    values = face_values(np.array([0, 0, 1]), np.array([1.0, 3.0, 2.0]), np.array([[1.0], [2.0], [5.0]]), 3)
    np.testing.assert_allclose(values[:, 0], [(1 + 6) / 4, 5.0, 0.0])


def _floor_block_lamp(path, shared_points, block_shared_points=True, n=8, double_sided=False):
    """A 2 m floor of n x n quads (its faces sharing their points or not; n = 8: each larger than the patch
    size, gridded patches; n = 40: clusters), a 0.4 m block on it and a small lamp above: a contact shadow the
    refinement follows across the floor's faces. ``double_sided``: the floor is doubleSided."""
    from pxr import Usd, UsdGeom

    from warprad.authoring import author_stage, block_on_floor, grid_quads

    floor = grid_quads((0, 0, 0), (2, 0, 0), (0, 0, -2), n, n)
    block = block_on_floor((0.8, 0.0, -1.2), 0.4)
    lamp = [[(0.75, 1.2, -0.65), (0.75, 1.2, -0.75), (0.85, 1.2, -0.75), (0.85, 1.2, -0.65)]]
    path = author_stage(
        path,
        [
            {"name": "Floor", "faces": floor, "diffuse": (0.5,) * 3, "shared_points": shared_points},
            {"name": "Block", "faces": block, "diffuse": (0.5,) * 3, "shared_points": block_shared_points},
            {"name": "Lamp", "faces": lamp, "emissive": (50,) * 3, "diffuse": (0,) * 3},
        ],
    )
    if double_sided:
        stage = Usd.Stage.Open(str(path))
        UsdGeom.Mesh(stage.GetPrimAtPath("/World/Floor")).CreateDoubleSidedAttr(True)
        stage.GetRootLayer().Save()
    return path


@pytest.mark.parametrize("n, double_sided", [(8, False), (8, True), (40, False), (40, True)])
def test_faces_that_do_not_share_their_points_bake_as_faces_that_do(tmp_path, n, double_sided):
    """A mesh's faces need not share points (a triangle soup, points split at UV seams): smoothing groups, the
    refinement rule and the clusters' reconstruction join them over welded positions, so every point copy reads
    what the one shared point of the same mesh reads, and the faces (refined alike) read the same. The same
    triangles in the same order draw the same rays, so the two bakes agree to rounding (n = 8: plain patches;
    n = 40: 5 cm quads in clusters beside plain patches by the block; each also doubleSided, both sides).

    Measured before the welding, n = 40: the soup's point copies differed from the shared points by 1.3 %
    (median; 6.7 % at the 90th percentile), and its refinement, comparing patches within a face only, ended
    with 1,997 patches against 2,225."""
    import warprad

    shape = {"n": n, "double_sided": double_sided}
    welded = warprad.bake(_floor_block_lamp(tmp_path / "welded.usda", True, **shape), rays_per_patch=128)
    soup = warprad.bake(_floor_block_lamp(tmp_path / "soup.usda", False, **shape), rays_per_patch=128)
    assert welded.summary["refined_faces"] > 0
    assert soup.summary["refined_faces"] == welded.summary["refined_faces"]
    assert soup.patches.count == welded.patches.count
    assert (soup.patches.clusters is not None) == (n == 40)
    np.testing.assert_allclose(soup.face_radiosity, welded.face_radiosity, rtol=1e-9, atol=1e-12)
    # Each of the soup floor's points reads the shared point at its position (the other meshes are the same).
    key = lambda points: [tuple(np.round(p, 6)) for p in points]  # noqa: E731  (float32 points)
    rows = np.arange(len(soup.scene.points))
    for shared, copies in zip(welded.scene.meshes, soup.scene.meshes):
        ours = slice(shared.first_point, shared.first_point + shared.point_count)
        at = {k: shared.first_point + i for i, k in enumerate(key(welded.scene.points[ours]))}
        theirs = slice(copies.first_point, copies.first_point + copies.point_count)
        rows[theirs] = [at[k] for k in key(soup.scene.points[theirs])]
        assert (copies.point_count > shared.point_count) == shared.prim_path.endswith("Floor")
    np.testing.assert_allclose(soup.point_radiosity, welded.point_radiosity[rows], rtol=1e-9, atol=1e-12)
    if double_sided and n == 40:  # each side's values of the doubleSided clustered floor
        (our_faces, our_points), (their_faces, their_points) = welded.side_values, soup.side_values
        np.testing.assert_allclose(their_faces, our_faces, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(their_points, our_points[:, rows], rtol=1e-9, atol=1e-12)
        assert not np.allclose(our_points[0], our_points[1])  # the sides differ: a test of each


def test_a_point_split_at_a_crease_reads_its_own_side(tmp_path):
    """Where a mesh's faces meet at a crease (the block's 90-degree edges), a point each face has a copy of
    reads the vertex of its own side: the lamp-lit top's copy at a top corner reads brighter than the shared
    point of the same block (the mean over the three sides), and the sides' copies darker."""
    import warprad

    shared = warprad.bake(_floor_block_lamp(tmp_path / "shared.usda", True), rays_per_patch=128)
    split = warprad.bake(_floor_block_lamp(tmp_path / "split.usda", True, False), rays_per_patch=128)
    corner = np.array([0.8, 0.4, -1.2])

    def at_corner(result):
        block = next(m for m in result.scene.meshes if m.prim_path.endswith("Block"))
        rows = block.first_point + np.arange(block.point_count)
        rows = rows[np.linalg.norm(result.scene.points[rows] - corner, axis=1) < 1e-6]  # float32 points
        return rows, result.point_radiosity[rows, 0]

    (one,), (mean,) = at_corner(shared)
    rows, copies = at_corner(split)
    assert len(rows) == 3  # top, and the two sides meeting there
    top = np.argmax(copies)
    assert copies[top] > 1.5 * mean and np.delete(copies, top).max() < mean


def test_a_clustered_point_split_at_a_crease_reads_its_own_side(tmp_path):
    """The same on clustered faces: the scaling stage's dense block (60 x 60 floor, 12 x 12 quads a side, each
    side a grid of points of its own) under a sun. At the middle of the edge between the top and the +z side,
    the top's copy reads what the top reads one point in (within 2 %), the side's copy what the side reads one
    point down, and the two differ (measured 0.649 and 0.530)."""
    import warprad
    from benchmarks.dense import scaling_stage

    scaling_stage(tmp_path / "stage.usdc", 60)
    result = warprad.bake(tmp_path / "stage.usdc", rays_per_patch=128)
    assert result.patches.clusters is not None
    block = next(m for m in result.scene.meshes if m.prim_path.endswith("Block"))
    rows = block.first_point + np.arange(block.point_count)

    def at(x, y, z):
        return rows[np.linalg.norm(result.scene.points[rows] - (x, y, z), axis=1) < 1e-6]

    step = 0.4 / 12
    copies = at(1.0, 0.4, -0.8)
    assert len(copies) == 2
    top_in, side_in = (result.point_radiosity[at(*p)[0], 0] for p in ((1.0, 0.4, -0.8 - step), (1.0, 0.4 - step, -0.8)))
    assert abs(top_in - side_in) > 0.1 * top_in
    # One copy each: the top's and the side's (sorted, as the two neighbours' values).
    np.testing.assert_allclose(np.sort(result.point_radiosity[copies, 0]), np.sort([top_in, side_in]), rtol=0.02)
