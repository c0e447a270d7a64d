"""Reading stages (winding, n-gons, materials) and the output layer's contract."""

import hashlib
import math

import numpy as np
import pytest
from conftest import author_stage, power_received, read_primvar
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade

import warprad
from warprad.usd_in import DEFAULT_RHO, read_scene

SQUARE = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]  # faces +z
EMITTER_ABOVE = {
    "name": "Emitter",
    "faces": [[(0, 0, 1), (0, 1, 1), (1, 1, 1), (1, 0, 1)]],
    "diffuse": (0, 0, 0),
    "emissive": (1, 1, 1),
}


def test_output_layer_is_a_non_destructive_sublayer(two_squares, tmp_path):
    before = hashlib.sha256(two_squares.read_bytes()).hexdigest()
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    out = out_dir / "squares.radiosity.usda"
    result = warprad.bake(two_squares)
    result.write(out, out_dir / "preview.png")
    assert hashlib.sha256(two_squares.read_bytes()).hexdigest() == before
    layer = Sdf.Layer.FindOrOpen(str(out))
    assert list(layer.subLayerPaths) == ["../squares.usda"]
    specs = []
    layer.Traverse(layer.pseudoRoot.path, lambda p: specs.append(layer.GetObjectAtPath(p)))
    prims = [s for s in specs if isinstance(s, Sdf.PrimSpec)]
    assert prims and all(s.specifier == Sdf.SpecifierOver for s in prims)
    data = layer.customLayerData["warprad"]
    assert data["version"] == warprad.__version__
    assert data["settings"]["rays_per_patch"] == 512
    assert data["summary"]["patches"] == result.patches.count
    assert sorted(p.name for p in out_dir.iterdir()) == ["preview.png", "squares.radiosity.usda"]


def test_primvars_have_documented_interpolation_and_lengths(two_squares, tmp_path):
    out = tmp_path / "o.usda"
    warprad.bake(two_squares).write(out)
    stage = Usd.Stage.Open(str(out))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Receiver"))
    radiosity = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("radiosity")
    assert radiosity.GetInterpolation() == "uniform"
    assert radiosity.GetTypeName() == Sdf.ValueTypeNames.Color3fArray
    assert len(radiosity.Get()) == len(mesh.GetFaceVertexCountsAttr().Get())
    assert "emissiveColor" in radiosity.GetAttr().GetDocumentation()
    display = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("displayColor")
    assert display.GetInterpolation() == "vertex"
    values = np.asarray(display.Get())
    assert len(values) == len(mesh.GetPointsAttr().Get())
    assert values.min() >= 0 and values.max() <= 1 and values.max() > 0.5


def test_emitter_alone_reads_its_emission(tmp_path):
    path = author_stage(
        tmp_path / "e.usda", [{"name": "Light", "faces": [SQUARE], "diffuse": (0.5,) * 3, "emissive": (3, 2, 1)}]
    )
    out = tmp_path / "o.usda"
    warprad.bake(path).write(out)
    np.testing.assert_allclose(read_primvar(out, "/World/Light")[0], [[3, 2, 1]], rtol=1e-6)


def lit_receiver(tmp_path, receiver, name="r.usda"):
    path = author_stage(tmp_path / name, [receiver, EMITTER_ABOVE])
    return warprad.bake(path).face_radiosity[0, 0]


@pytest.mark.parametrize(
    "variant",
    [
        {"orientation": "leftHanded"},
        {"scale": (1, 1, -1)},  # mirrored in its own plane
    ],
)
def test_winding_follows_orientation_and_mirroring(tmp_path, variant):
    facing_up = lit_receiver(tmp_path, {"name": "R", "faces": [SQUARE], "diffuse": (0.5,) * 3})
    if "scale" in variant:  # mirror a square that faces down: it ends up facing up
        flipped = dict(variant, name="R", faces=[SQUARE[::-1]], diffuse=(0.5,) * 3)
        assert lit_receiver(tmp_path, flipped, "m.usda") == pytest.approx(facing_up, rel=0.005)  # other patches, same F
    else:
        facing_down = dict(variant, name="R", faces=[SQUARE], diffuse=(0.5,) * 3)
        assert facing_up > 0.09 and lit_receiver(tmp_path, facing_down, "l.usda") == 0.0


def test_ngons_are_triangulated_and_mapped_back(tmp_path):
    hexagon = [(math.cos(a), math.sin(a), 0.0) for a in np.linspace(0, 2 * math.pi, 7)[:-1]]
    path = author_stage(tmp_path / "h.usda", [{"name": "Hex", "faces": [hexagon, SQUARE], "diffuse": (0.5,) * 3}])
    scene = read_scene(path)
    assert scene.face_count == 2
    assert np.bincount(scene.triangle_face).tolist() == [4, 2]


# An L, listed from beside its reflex corner (1, 1): the fan from (2, 1) folds over the
# missing quarter x, y > 1 and leaves half of the L's lower arm bare.
L_SHAPE = [(2, 1, 0), (1, 1, 0), (1, 2, 0), (0, 2, 0), (0, 0, 0), (2, 0, 0)]
L_HALVES = [[(0, 0, 0), (2, 0, 0), (2, 1, 0), (0, 1, 0)], [(0, 1, 0), (1, 1, 0), (1, 2, 0), (0, 2, 0)]]


@pytest.mark.parametrize("orientation", ["rightHanded", "leftHanded"])
def test_concave_polygons_are_ear_clipped_not_fanned(tmp_path, orientation):
    from warprad.patches import make_patches

    path = author_stage(tmp_path / "l.usda", [{"name": "L", "faces": [L_SHAPE], "orientation": orientation}])
    scene = read_scene(path)
    corners = scene.points[scene.triangles]
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    assert 0.5 * np.linalg.norm(cross, axis=1).sum() == pytest.approx(3.0, rel=1e-12)  # the L's area, no fold
    assert len(set(np.sign(cross[:, 2]))) == 1  # one winding
    assert make_patches(scene, 0.25).area.sum() == pytest.approx(3.0, rel=1e-9)


# A dart listed from its tip: the fan from (0, 0) folds over the notch at (1, 1), covering area 3 for 1.
DART = [(0, 0, 0), (2, 1, 0), (0, 2, 0), (1, 1, 0)]


@pytest.mark.parametrize("orientation", ["rightHanded", "leftHanded"])
def test_a_concave_quad_is_ear_clipped_and_convex_quads_fanned(tmp_path, orientation):
    faces = [SQUARE, DART, SQUARE[1:] + SQUARE[:1]]
    path = author_stage(tmp_path / "d.usda", [{"name": "D", "faces": faces, "orientation": orientation}])
    scene = read_scene(path)
    corners = scene.points[scene.triangles]
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    area = np.bincount(scene.triangle_face, weights=0.5 * np.linalg.norm(cross, axis=1))
    assert area.tolist() == pytest.approx([1.0, 1.0, 1.0], rel=1e-12)  # the dart's own area: no fold
    assert len(set(np.sign(cross[:, 2]))) == 1  # one winding
    fan = [[0, 1, 2], [0, 2, 3]] if orientation == "rightHanded" else [[0, 2, 1], [0, 3, 2]]
    convex = np.isin(scene.triangle_face, [0, 2])
    assert scene.triangles[convex].tolist() == fan + (np.array(fan) + 8).tolist()  # Hydra's fan, first corner


def test_concave_face_bakes_like_its_convex_halves(tmp_path):
    """Light received by an L-shaped face, exact view factors: as one concave face, as two rectangles."""
    light = {
        "name": "Light",
        "faces": [[(0, 0, 1), (0, 2, 1), (2, 2, 1), (2, 0, 1)]],
        "diffuse": (0, 0, 0),
        "emissive": (1, 1, 1),
    }
    one, halves = power_received(tmp_path, {"one": [L_SHAPE], "halves": L_HALVES}, light)
    assert one == pytest.approx(halves, rel=2e-3)


def test_material_fallbacks(tmp_path):
    path = author_stage(
        tmp_path / "m.usda",
        [
            {"name": "Painted", "faces": [SQUARE], "display_color": (0.2, 0.4, 0.6)},
            {"name": "Bare", "faces": [SQUARE]},
            {"name": "Shaded", "faces": [SQUARE], "display_color": (0.9, 0.9, 0.9), "diffuse": (0.1, 0.2, 0.3)},
        ],
    )
    scene = read_scene(path)
    np.testing.assert_allclose(scene.face_rho, [(0.2, 0.4, 0.6), DEFAULT_RHO, (0.1, 0.2, 0.3)])
    assert not scene.face_emission.any()
    assert any("no emissive surface" in w for w in scene.warnings)


def test_geom_subset_binds_its_own_material(tmp_path):
    path = author_stage(tmp_path / "s.usda", [{"name": "Two", "faces": [SQUARE, SQUARE], "diffuse": (0.5,) * 3}])
    stage = Usd.Stage.Open(str(path))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Two"))
    subset = UsdGeom.Subset.CreateGeomSubset(mesh, "glow", UsdGeom.Tokens.face, [1], UsdShade.Tokens.materialBind)
    material = UsdShade.Material.Define(stage, "/World/Looks/Glow")
    shader = UsdShade.Shader.Define(stage, "/World/Looks/Glow/S")
    shader.CreateIdAttr("UsdPreviewSurface")
    shader.CreateInput("emissiveColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(5, 5, 5))
    material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    UsdShade.MaterialBindingAPI.Apply(subset.GetPrim()).Bind(material)
    stage.Save()
    scene = read_scene(path)
    np.testing.assert_allclose(scene.face_emission, [(0, 0, 0), (5, 5, 5)])
    np.testing.assert_allclose(scene.face_rho, [(0.5,) * 3, DEFAULT_RHO])


def test_refined_mesh_keeps_the_patch_detail(two_squares, tmp_path):
    out = tmp_path / "o.usda"
    result = warprad.bake(two_squares)
    result.write(out, refined_mesh=True)
    stage = Usd.Stage.Open(str(out))
    refined = UsdGeom.Mesh(stage.GetPrimAtPath("/WarpradRefined/World_Receiver"))
    counts = refined.GetFaceVertexCountsAttr().Get()
    assert len(counts) == np.count_nonzero(result.patches.face == 0)
    values = np.asarray(UsdGeom.PrimvarsAPI(refined).GetPrimvar("radiosity").Get())
    area = result.patches.area[result.patches.face == 0]
    assert np.average(values[:, 0], weights=area) == pytest.approx(result.face_radiosity[0, 0], rel=1e-5)
    assert values[:, 0].std() > 0  # the centre of the receiver is brighter than its corners
    assert UsdGeom.Imageable(stage.GetPrimAtPath("/World/Receiver")).ComputeVisibility() == "invisible"


def test_stage_metadata_carries_to_the_output(tmp_path):
    path = author_stage(
        tmp_path / "mm.usda",
        [{"name": "Light", "faces": [SQUARE], "emissive": (1, 1, 1)}],
        meters_per_unit=0.001,
        up_axis="Z",
    )
    out = tmp_path / "o.usda"
    warprad.bake(path).write(out)
    stage = Usd.Stage.Open(str(out))
    assert UsdGeom.GetStageMetersPerUnit(stage) == 0.001 and UsdGeom.GetStageUpAxis(stage) == "Z"
    assert stage.GetDefaultPrim().GetPath() == "/World"


def _grid_triangles(n):
    """(points, triangles) of an n x n grid of unit quads in z = 0, each cut in two, wound +z."""
    u, v = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    points = np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], axis=1).astype(float)
    i, j = (a.ravel() for a in np.meshgrid(np.arange(n), np.arange(n), indexing="ij"))
    q = np.stack([i * (n + 1) + j, (i + 1) * (n + 1) + j, (i + 1) * (n + 1) + j + 1, i * (n + 1) + j + 1], axis=1)
    return points, np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])


@pytest.mark.parametrize("case", ["consistent", "one_flipped", "unwelded", "unwelded_flipped", "three_way_edge"])
def test_winding_check_agrees_with_trimesh(case):
    """usd_in.winding_consistent against trimesh's is_winding_consistent after merge_vertices (its rule)."""
    trimesh = pytest.importorskip("trimesh")
    from warprad.usd_in import winding_consistent

    points, tris = _grid_triangles(5)
    if case == "one_flipped":
        tris[7] = tris[7][::-1]
    if case.startswith("unwelded"):  # every triangle its own points, equal positions to weld
        points, tris = points[tris.reshape(-1)], np.arange(3 * len(tris)).reshape(-1, 3)
        if case == "unwelded_flipped":
            tris[3] = tris[3][::-1]
    if case == "three_way_edge":  # a third triangle on an edge (and reversed): that edge is not judged
        tris = np.concatenate([tris, tris[:1, ::-1], tris[:1]])
    mesh = trimesh.Trimesh(points, tris, process=False, validate=False)
    mesh.merge_vertices()
    expected = bool(mesh.is_winding_consistent)
    assert expected == (case in ("consistent", "unwelded", "three_way_edge"))  # the cases test both answers
    assert winding_consistent(points, tris) == expected
