"""USD pipeline fidelity: UsdLux lights, instancing, purpose, holes, time, validation, API."""

import math

import numpy as np
import pytest
from conftest import author_stage, parallel_rectangles_ff, point_polygon_ff, read_primvar
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdValidation

import warprad

# Tolerances: about twice the largest error over seeds 0-4 at the test's settings (tools/measure_spreads.py,
# docs/testing.md); the geometric ones (polygons against circles) are deterministic.
TOL_RECT_LIGHT = 0.001  # seeds 0-4: -0.031 to +0.049 %
TOL_DISK_POLYGONS = 0.001  # the area-scaled 32-gon light over the 64-gon floor: +0.053 % from the circles' factor
TOL_DISK_LIGHT = 0.0012  # -0.061 to +0.015 % from the polygons' own factor (seeds 0-9)
TOL_ICOSPHERE = 0.003  # the area-scaled icosphere from straight below: +0.21 % from the sphere's factor
TOL_SPHERE_LIGHT = (
    0.002  # 8192 rays: -0.098 to +0.042 % from the icosphere's factor (+0.11 to +0.25 % from the sphere's)
)
TOL_PARTIAL_SKY = 0.0008  # -0.035 to +0.001 %
FLOOR = {
    "name": "Floor",
    "faces": [[(-0.5, -0.5, 0), (0.5, -0.5, 0), (0.5, 0.5, 0), (-0.5, 0.5, 0)]],
    "diffuse": (0.5,) * 3,
}


def add_light(path, kind, translate=(0, 0, 1), **attrs):
    stage = Usd.Stage.Open(str(path))
    light = getattr(UsdLux, kind).Define(stage, f"/World/{kind}")
    if translate is not None:
        light.AddTranslateOp().Set(Gf.Vec3d(*translate))
    for name, value in attrs.items():
        prim_attr = light.GetPrim().GetAttribute(f"inputs:{name}")
        if not prim_attr:
            getattr(light, f"Create{name[0].upper()}{name[1:]}Attr")(value)
        else:
            prim_attr.Set(value)
    stage.Save()
    return stage


def floor_under(tmp_path, kind, **attrs):
    path = author_stage(tmp_path / f"{kind}.usda", [FLOOR], up_axis="Z")
    add_light(path, kind, **attrs)
    return path


def test_rect_light_radiance_is_intensity_exposure_colour(tmp_path):
    path = floor_under(tmp_path, "RectLight", intensity=2.0, exposure=1.0, color=Gf.Vec3f(1, 0.5, 0.25))
    result = warprad.bake(path)
    expected = 0.5 * parallel_rectangles_ff(1, 1, 1) * np.array([4.0, 2.0, 1.0])
    np.testing.assert_allclose(result.face_radiosity[0], expected, rtol=TOL_RECT_LIGHT)
    out = tmp_path / "o.usda"
    result.write(out)
    stage = Usd.Stage.Open(str(out))
    assert not stage.GetPrimAtPath("/World/RectLight").GetAttribute("primvars:radiosity")  # lights get no primvars


def test_rect_light_normalize_divides_by_area(tmp_path):
    plain = warprad.bake(floor_under(tmp_path, "RectLight", intensity=3.0, width=2.0, height=1.0)).face_radiosity[0, 0]
    normal = floor_under(tmp_path / "..", "RectLight", intensity=3.0, width=2.0, height=1.0, normalize=True)
    assert warprad.bake(normal).face_radiosity[0, 0] == pytest.approx(plain / 2.0, rel=1e-6)


def test_disk_light_matches_the_coaxial_disk_factor(tmp_path):
    """The 32-gon light (scaled to the disk's area) over a 64-gon floor, against the polygons' own factor (analytic
    mode, Howell's values to 1e-5 in test_viewfactors); that factor is within TOL_DISK_POLYGONS of the circles'."""
    sides = 64
    disk = [(math.cos(a), math.sin(a), 0.0) for a in np.linspace(0, 2 * math.pi, sides, endpoint=False)]
    path = author_stage(
        tmp_path / "disk.usda", [{"name": "Floor", "faces": [disk], "diffuse": (0.5,) * 3}], up_axis="Z"
    )
    add_light(path, "DiskLight", radius=1.0)
    polygons = warprad.bake(path, form_factors="analytic").face_radiosity[0, 0]
    assert polygons == pytest.approx(0.5 * (3 - math.sqrt(5)) / 2, rel=TOL_DISK_POLYGONS)  # n-gons vs circles
    assert warprad.bake(path).face_radiosity[0, 0] == pytest.approx(polygons, rel=TOL_DISK_LIGHT)


def test_disk_and_cylinder_lights_have_their_shapes_area(tmp_path):
    """The polygons a DiskLight and a CylinderLight become have the disk's and the tube side's area (pi r^2,
    2 pi r length), so an unnormalized light emits the shape's power; inscribed they were 0.64 % short."""
    disk = warprad.bake(floor_under(tmp_path, "DiskLight", radius=0.4))
    tube = warprad.bake(floor_under(tmp_path / "..", "CylinderLight", radius=0.1, length=1.0))
    for result, prim, area in (
        (disk, "/World/DiskLight", math.pi * 0.4**2),
        (tube, "/World/CylinderLight", 0.2 * math.pi),
    ):
        light = next(m for m in result.scene.meshes if m.prim_path == prim)
        faces = (result.patches.face >= light.first_face) & (result.patches.face < light.first_face + light.face_count)
        assert result.patches.area[faces].sum() == pytest.approx(area, rel=1e-6)


def sphere_light_floor(folder):
    """A 0.04 m square floor (z = 0, facing +z) under a SphereLight of radius 0.5 and intensity 8 at height 2."""
    e = 0.02
    tiny = {"name": "Floor", "faces": [[(-e, -e, 0), (e, -e, 0), (e, e, 0), (-e, e, 0)]], "diffuse": (0.5,) * 3}
    path = author_stage(folder / "sphere.usda", [tiny], up_axis="Z")
    add_light(path, "SphereLight", translate=(0, 0, 2), radius=0.5, intensity=8.0)
    return path


def tessellated_factor(result, prim_path, half_width, n=8):
    """The factor from the floor square [-w, w]^2 (z = 0, facing +z) to the triangles a light became (those facing it:
    a convex light hides the rest), by Lambert's contour integral at n x n points of the floor."""
    mesh = next(m for m in result.scene.meshes if m.prim_path == prim_path)
    scene = result.scene
    mine = (scene.triangle_face >= mesh.first_face) & (scene.triangle_face < mesh.first_face + mesh.face_count)
    corners = scene.points[scene.triangles[mine]]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    grid = (np.arange(n) + 0.5) / n * 2 * half_width - half_width
    total = 0.0
    for x in grid:
        for y in grid:
            point = np.array([x, y, 0.0])
            facing = np.einsum("ij,ij->i", normals, point - corners.mean(axis=1)) > 0
            total += sum(point_polygon_ff(point, (0, 0, 1), tri) for tri in corners[facing])
    return total / n**2


def test_sphere_light_matches_the_factor_of_its_icosphere(tmp_path):
    """The light is an icosphere scaled to the sphere's area (4 pi r^2; inscribed, it was 1.9 % short and a bake read
    -1.8 to -1.9 % against the sphere). The bake is held to that icosphere's own factor, and the icosphere's factor
    from straight below to the sphere's (r / d)^2 (a Lambertian sphere: irradiance pi L (r / d)^2)."""
    path = sphere_light_floor(tmp_path)
    result = warprad.bake(path, rays_per_patch=8192)  # the emitter samples follow: 4096
    light = next(m for m in result.scene.meshes if m.prim_path == "/World/SphereLight")
    light_faces = (result.patches.face >= light.first_face) & (
        result.patches.face < light.first_face + light.face_count
    )
    assert result.patches.area[light_faces].sum() == pytest.approx(4 * math.pi * 0.5**2, rel=1e-6)
    factor = tessellated_factor(result, "/World/SphereLight", 0.02)
    assert factor == pytest.approx((0.5 / 2) ** 2, rel=TOL_ICOSPHERE)
    assert result.face_radiosity[0, 0] == pytest.approx(0.5 * 8.0 * factor, rel=TOL_SPHERE_LIGHT)


def test_dome_portals_guide_sampling_only(tmp_path):
    """A PortalLight and a DomeLight's portals relationship change no value and warn nothing (UsdLux: a portal
    guides a renderer's sampling of the dome; the sky rays see all of it)."""
    path = floor_under(tmp_path, "DomeLight", translate=None, intensity=2.0)
    plain = warprad.bake(path).face_radiosity
    stage = add_light(path, "PortalLight", translate=(0, 0, 2))
    UsdLux.DomeLight(stage.GetPrimAtPath("/World/DomeLight")).CreatePortalsRel().AddTarget("/World/PortalLight")
    stage.Save()
    result = warprad.bake(path)
    np.testing.assert_array_equal(result.face_radiosity, plain)
    assert not [w for w in result.scene.warnings if "ortal" in w], result.scene.warnings


def test_colour_temperature_tints_the_light(tmp_path):
    path = floor_under(tmp_path, "RectLight", enableColorTemperature=True, colorTemperature=3000.0)
    value = warprad.bake(path).face_radiosity[0]
    tint = np.asarray(UsdLux.BlackbodyTemperatureAsRgb(3000.0))
    np.testing.assert_allclose(value / value[0], tint / tint[0], rtol=1e-6)


def test_dome_light_lights_an_open_plane_from_the_whole_sky(tmp_path):
    path = floor_under(tmp_path, "DomeLight", translate=None, intensity=2.0)
    result = warprad.bake(path)
    np.testing.assert_allclose(result.face_radiosity[0], 0.5 * 2.0, rtol=1e-6)
    assert result.summary["energy"]["external"] > 0
    from warprad.preview import render_preview, tone_map

    image = render_preview(result, resolution=32)  # the sky around the plane: the dome's radiance, tone-mapped
    assert np.array_equal(image[0, 0], tone_map(np.full(3, 2.0), result.display_scale))


def partial_sky_stage(folder):
    """The unit floor under a black unit square at height 1, lit by a DomeLight of intensity 2: the floor sees the sky
    through its rays that escape, B = 0.5 x 2 x (1 - F(parallel unit squares))."""
    roof = {
        "name": "Roof",
        "faces": [[(-0.5, -0.5, 1), (-0.5, 0.5, 1), (0.5, 0.5, 1), (0.5, -0.5, 1)]],
        "diffuse": (0.0,) * 3,
    }
    path = author_stage(folder / "partial_sky.usda", [FLOOR, roof], up_axis="Z")
    add_light(path, "DomeLight", translate=None, intensity=2.0)
    return path


def test_dome_light_is_seen_through_the_rays_that_escape(tmp_path):
    result = warprad.bake(partial_sky_stage(tmp_path))
    expected = 0.5 * 2.0 * (1 - parallel_rectangles_ff(1, 1, 1))
    assert result.face_radiosity[0, 0] == pytest.approx(expected, rel=TOL_PARTIAL_SKY)


def test_no_external_light_costs_nothing(two_squares):
    result = warprad.bake(two_squares)
    assert result.external_incident is None and result.timings_s["external_light"] < 0.01


@pytest.mark.parametrize("normalize", [True, False])
def test_distant_light_is_a_sun(tmp_path, normalize):
    path = floor_under(tmp_path, "DistantLight", translate=None, intensity=3.0, normalize=normalize)
    result = warprad.bake(path)
    half = math.radians(0.53) / 2
    irradiance = 3.0 if normalize else 3.0 * 2 * math.pi * (1 - math.cos(half))
    # The sun points down -Z onto a floor facing +Z: B = rho E / pi.
    assert result.face_radiosity[0, 0] == pytest.approx(0.5 * irradiance / math.pi, rel=1e-4)


def tilted_sun_stage(folder):
    """The unit floor under a normalized DistantLight of intensity 3 tilted 60 degrees from the zenith:
    B = 0.5 x 3 cos 60 / pi."""
    path = floor_under(folder, "DistantLight", translate=None, intensity=3.0, normalize=True)
    stage = Usd.Stage.Open(str(path))
    UsdGeom.Xformable(stage.GetPrimAtPath("/World/DistantLight")).AddRotateXOp().Set(60.0)
    stage.Save()
    return path


def test_tilted_sun_irradiance_follows_the_cosine(tmp_path):
    # Over the sun's 0.53-degree disk cos(theta) averages 5e-6 below cos 60.
    result = warprad.bake(tilted_sun_stage(tmp_path))
    assert result.face_radiosity[0, 0] == pytest.approx(
        0.5 * 3.0 * 0.5 / math.pi, rel=1.5e-5
    )  # seeds 0-4: -4.9e-6 to -6.3e-6


def test_distant_light_casts_shadows(tmp_path):
    roof = {
        "name": "Roof",
        "faces": [[(-1, -1, 1), (-1, 1, 1), (1, 1, 1), (1, -1, 1)]],
        "diffuse": (0.5,) * 3,
    }  # faces down
    path = author_stage(tmp_path / "shade.usda", [FLOOR, roof], up_axis="Z")
    add_light(path, "DistantLight", translate=None, intensity=3.0, normalize=True)
    assert warprad.bake(path).face_radiosity[0, 0] == 0.0


def test_ignored_light_attributes_are_warned_about(tmp_path):
    path = floor_under(tmp_path, "RectLight")
    stage = Usd.Stage.Open(str(path))
    UsdLux.RectLight(stage.GetPrimAtPath("/World/RectLight")).CreateTextureFileAttr("light.png")
    stage.Save()
    assert any("texture:file" in w for w in warprad.bake(path).scene.warnings)


def instanced_stage(tmp_path):
    path = author_stage(
        tmp_path / "inst.usda",
        [
            {
                "name": "Emitter",
                "faces": [[(0, 0, 2), (0, 4, 2), (4, 4, 2), (4, 0, 2)]],
                "diffuse": (0, 0, 0),
                "emissive": (1, 1, 1),
            }
        ],
        up_axis="Z",
    )
    stage = Usd.Stage.Open(str(path))
    proto = UsdGeom.Mesh.Define(stage, "/Prototypes/Tile/Geom")
    proto.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)])
    proto.CreateFaceVertexCountsAttr([4])
    proto.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    proto.CreateDisplayColorPrimvar().Set([(0.5, 0.5, 0.5)])
    stage.GetPrimAtPath("/Prototypes").SetSpecifier(Sdf.SpecifierClass)
    for name, x, z in (("Near", 0, 1.5), ("Far", 2, 0.0)):
        xform = UsdGeom.Xform.Define(stage, f"/World/{name}")
        xform.AddTranslateOp().Set(Gf.Vec3d(x, 0, z))
        xform.GetPrim().GetReferences().AddInternalReference("/Prototypes/Tile")
        xform.GetPrim().SetInstanceable(True)
    instancer = UsdGeom.PointInstancer.Define(stage, "/World/Scatter")
    tile = UsdGeom.Xform.Define(stage, "/World/Scatter/Protos/Tile")
    tile.GetPrim().GetReferences().AddInternalReference("/Prototypes/Tile")
    instancer.CreatePrototypesRel().SetTargets([tile.GetPath()])
    instancer.CreateProtoIndicesAttr([0, 0])
    instancer.CreatePositionsAttr([(0, 2, 1.0), (2, 2, 0.3)])
    stage.Save()
    return path


def test_instances_are_baked_apart_and_de_instanced(tmp_path):
    path = instanced_stage(tmp_path)
    result = warprad.bake(path)
    by_path = {m.prim_path: result.face_radiosity[m.first_face, 0] for m in result.scene.meshes}
    assert by_path["/World/Near/Geom"] > 1.5 * by_path["/World/Far/Geom"] > 0
    assert by_path["/World/Scatter/instance_0/Tile/Geom"] > by_path["/World/Scatter/instance_1/Tile/Geom"] > 0
    assert "/Prototypes/Tile/Geom" not in by_path and "/World/Scatter/Protos/Tile/Geom" not in by_path
    out = tmp_path / "o.usda"
    result.write(out)
    stage = Usd.Stage.Open(str(out))
    assert not stage.GetPrimAtPath("/World/Near").IsInstance()
    near = read_primvar(out, "/World/Near/Geom")[0][0, 0]
    far = read_primvar(out, "/World/Far/Geom")[0][0, 0]
    assert near == pytest.approx(by_path["/World/Near/Geom"], rel=1e-6) and far < near
    baked = [p for p in stage.GetPrimAtPath("/WarpradInstances").GetChildren()]
    assert len(baked) == 2 and all(p.IsA(UsdGeom.Mesh) for p in baked)
    assert UsdGeom.Imageable(stage.GetPrimAtPath("/World/Scatter")).ComputeVisibility() == "invisible"
    assert validation_errors(stage) == []


def validation_errors(stage):
    context = UsdValidation.ValidationContext(UsdValidation.ValidationRegistry().GetOrLoadAllValidators())
    return [
        f"{e.GetName()}: {e.GetMessage()}"
        for e in context.Validate(stage)
        if e.GetType() == UsdValidation.ValidationErrorType.Error
    ]


def test_output_layer_validates(tmp_path):
    from conftest import CORNELL

    out = tmp_path / "cornell.radiosity.usda"
    import shutil

    shutil.copy(CORNELL, tmp_path / "cornell.usda")
    warprad.bake(tmp_path / "cornell.usda", rays_per_patch=64).write(out, refined_mesh=True)
    assert validation_errors(Usd.Stage.Open(str(out))) == []


def test_purpose_and_visibility_decide_what_is_baked(tmp_path):
    meshes = [dict(FLOOR, name=n) for n in ("Render", "Proxy", "Guide", "Hidden")]
    path = author_stage(
        tmp_path / "purpose.usda",
        meshes + [{"name": "L", "faces": [[(0, 0, 1), (0, 1, 1), (1, 1, 1)]], "emissive": (1, 1, 1)}],
        up_axis="Z",
    )
    stage = Usd.Stage.Open(str(path))
    for name, purpose in (("Render", "render"), ("Proxy", "proxy"), ("Guide", "guide")):
        UsdGeom.Imageable(stage.GetPrimAtPath(f"/World/{name}")).CreatePurposeAttr(purpose)
    UsdGeom.Imageable(stage.GetPrimAtPath("/World/Hidden")).MakeInvisible()
    stage.Save()
    baked = {m.prim_path for m in warprad.bake(path).scene.meshes}
    assert baked == {"/World/Render", "/World/L"}


def test_hole_faces_let_light_through(tmp_path):
    cover = {
        "name": "Cover",
        "faces": [[(-1, -1, 0.5), (-1, 1, 0.5), (1, 1, 0.5), (1, -1, 0.5)]],
        "diffuse": (0.5,) * 3,
    }
    path = author_stage(tmp_path / "hole.usda", [FLOOR, cover], up_axis="Z")
    add_light(path, "RectLight")
    assert warprad.bake(path).face_radiosity[0, 0] == 0.0
    stage = Usd.Stage.Open(str(path))
    UsdGeom.Mesh(stage.GetPrimAtPath("/World/Cover")).CreateHoleIndicesAttr([0])
    stage.Save()
    result = warprad.bake(path)
    assert result.face_radiosity[0, 0] == pytest.approx(0.5 * parallel_rectangles_ff(1, 1, 1), rel=0.01)
    assert result.face_radiosity[1, 0] == 0.0  # the hole face still gets its value


def test_time_code_moves_the_geometry(tmp_path):
    path = floor_under(tmp_path, "RectLight")
    stage = Usd.Stage.Open(str(path))
    op = UsdGeom.Xformable(stage.GetPrimAtPath("/World/Floor")).AddTranslateOp()
    op.Set(Gf.Vec3d(0, 0, 0), 1.0)
    op.Set(Gf.Vec3d(0, 0, 0.5), 2.0)
    stage.Save()
    near = warprad.bake(path, time=2.0).face_radiosity[0, 0]
    far = warprad.bake(path, time=1.0).face_radiosity[0, 0]
    assert near == pytest.approx(0.5 * parallel_rectangles_ff(1, 1, 0.5), rel=0.01)
    assert far == pytest.approx(0.5 * parallel_rectangles_ff(1, 1, 1), rel=0.01)


def test_form_factor_export_round_trips(two_squares, tmp_path):
    result = warprad.bake(two_squares)
    out = tmp_path / "ff.npz"
    result.export_form_factors(out)
    data = np.load(out)
    import scipy.sparse

    F = scipy.sparse.csr_matrix((data["values"], data["indices"], data["indptr"]))
    assert (F != result.form_factors.to_scipy()).nnz == 0
    np.testing.assert_array_equal(data["patch_face"], result.patches.face)
    faces = result.face_form_factors().toarray()
    assert faces[0, 1] == pytest.approx(parallel_rectangles_ff(1, 1, 1), rel=0.01) and faces[0, 0] == 0
    area = np.bincount(data["patch_face"], weights=data["patch_area"])
    assert area[0] * faces[0, 1] == pytest.approx(area[1] * faces[1, 0], rel=0.01)  # reciprocity


def test_display_color_fallback_honours_its_interpolation(tmp_path):
    path = author_stage(
        tmp_path / "dc.usda",
        [{"name": "Two", "faces": [[(0, 0, 0), (1, 0, 0), (1, 1, 0)], [(0, 0, 0), (1, 1, 0), (0, 1, 0)]]}],
    )
    stage = Usd.Stage.Open(str(path))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Two"))
    mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.uniform).Set([(0.1, 0.2, 0.3), (0.4, 0.5, 0.6)])
    stage.Save()
    from warprad.usd_in import read_scene

    np.testing.assert_allclose(read_scene(path).face_rho, [(0.1, 0.2, 0.3), (0.4, 0.5, 0.6)])
    mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex).Set([(0.0, 0.0, 0.0), (0.3, 0.3, 0.3), (0.6, 0.6, 0.6)] * 2)
    stage.Save()
    np.testing.assert_allclose(read_scene(path).face_rho[:, 0], [0.3, 0.3])


def test_bake_accepts_an_open_stage(two_squares):
    stage = Usd.Stage.Open(str(two_squares))
    result = warprad.bake(stage)
    assert result.face_radiosity[0, 0] == pytest.approx(0.5 * parallel_rectangles_ff(1, 1, 1), rel=0.01)


def test_cylinder_light_emits_from_its_side(tmp_path):
    plain = floor_under(tmp_path, "CylinderLight", radius=0.1, length=1.0, intensity=2.0)
    result = warprad.bake(plain)
    assert result.face_radiosity[0, 0] > 0
    light = next(m for m in result.scene.meshes if m.output == "light")
    assert light.face_count > 0 and np.all(result.scene.face_emission[light.first_face :] == 2.0)
    normalized = floor_under(tmp_path / "..", "CylinderLight", radius=0.1, length=1.0, intensity=2.0, normalize=True)
    side_area = sum(f for f in [warprad.bake(normalized).scene.face_emission[light.first_face, 0]])
    # normalize divides by the emitting (side) area of the 32-sided tube, about 2 pi r L
    assert 2.0 / side_area == pytest.approx(2 * math.pi * 0.1 * 1.0, rel=0.01)
