"""Read a USD stage into a :class:`~warprad.scene.Scene`.

Every visible ``UsdGeom.Mesh`` of purpose ``default`` or ``render`` is read in
world space (``UsdGeom.XformCache`` at the bake's time code), convex polygons are
fan triangulated as Hydra does and concave ones ear-clipped, and each triangle
remembers its source face.
Triangles wind counter-clockwise around the face's front normal: a
``leftHanded`` orientation or a mirroring transform flips the winding.

Reflectance per face comes from the bound material (``full`` purpose): its
MaterialX surface (:mod:`warprad.usd_materialx`, inlined or in a ``.mtlx``
document) or UsdPreviewSurface ``diffuseColor`` (a value, a UsdUVTexture, or a
UsdPrimvarReader's primvar averaged per face), then ``primvars:displayColor``,
then :data:`DEFAULT_RHO` (UsdPreviewSurface's own default). Reflectance outside
[0, 1] is refused; above 0.999 it is clamped to 0.999 with a warning. Emission is
``emissiveColor`` (radiance), 0 when absent; negative or NaN emission, and
emission above :data:`MAX_RADIANCE`, is refused.
``doubleSided`` meshes reflect and receive on both sides.

USD's composition errors (a sublayer, reference or payload that cannot be opened)
become warnings naming the asset and the prim, or errors with ``strict``.
"""

import re
from dataclasses import replace
from pathlib import Path

import mapbox_earcut
import numpy as np
from pxr import Sdf, Tf, Usd, UsdGeom, UsdLux, UsdShade

from . import dome as domes
from . import preflight, usd_lights, usd_materialx, usd_textures
from .errors import WarpradError
from .images import DEFAULT_MAX_MEGAPIXELS
from .scene import Camera, Scene, SourceMesh

DEFAULT_RHO = (0.18, 0.18, 0.18)
MAX_RHO = 0.999  # rho = 1 makes (I - rho F) singular in a closed scene
# Texels this far outside [0, 1] are colour-conversion rounding (8-bit sRGB white decodes to 1 + 2.4e-5):
# clipped without a warning.
TEXEL_ROUNDING = 1e-3
# Radiosity is at most emission / (1 - max rho) (F's rows sum to <= 1), so emission up to
# this keeps every output radiance within float32 (the layer's color3f).
MAX_RADIANCE = float(np.finfo(np.float32).max) * (1.0 - MAX_RHO)
BAKED_PURPOSES = (UsdGeom.Tokens.default_, UsdGeom.Tokens.render)


def open_stage(path) -> Usd.Stage:
    path = Path(path)
    if not path.exists():
        raise WarpradError(path, "no such file")
    if not path.is_file():
        raise WarpradError(path, "not a file")
    if not Sdf.FileFormat.FindByExtension(path.suffix.lstrip(".") or "none"):
        raise WarpradError(path, f"not a USD file (unknown extension '{path.suffix}')")
    with Tf.DiagnosticTrap() as trap:  # USD's own warnings become the reader's (see composition_warnings)
        try:
            stage = Usd.Stage.Open(str(path), Usd.Stage.LoadAll)
        except Tf.ErrorException as exc:
            trap.Clear()
            raise WarpradError(path, f"cannot read USD: {usd_error_reason(exc)}") from None
        trap.Clear()
    if stage is None:
        raise WarpradError(path, "cannot read USD")
    return stage


def usd_error_reason(exc: Exception) -> str:
    """The first error's own text from a Tf.ErrorException, not the C++ function that raised it."""
    reasons = [" ".join(str(getattr(e, "commentary", "")).split()) for e in exc.args]
    reasons = [r for r in reasons if r]
    text = reasons[0] if reasons else " ".join(str(exc).split())
    return text[:300]


# An asset named in a composition error: @path@, or @path:SDF_FORMAT_ARGS:...@.
_ERROR_ASSET = re.compile(r"@([^@:]+)(?::SDF_FORMAT_ARGS[^@]*)?@")


def composition_problems(stage: Usd.Stage) -> list[str]:
    """USD's composition errors (missing or unreadable sublayers, references, payloads), one line each.

    A ``.mtlx`` document is left to warprad.usd_materialx: USD cannot compose one
    (usd-core has no usdMtlx plugin), so it reads the materials bound from there
    itself, and warns there, once per material, when the document is missing.
    """
    problems = []
    for error in stage.GetCompositionErrors():
        text = " ".join(str(error).split()).removesuffix(".").removesuffix("; skipping")
        asset = _ERROR_ASSET.search(text)
        if asset and asset.group(1).lower().endswith(".mtlx"):
            continue
        site = getattr(error, "rootSite", None)
        prim = str(site.path) if site is not None else ""
        problems.append(text if prim in ("", "/") else f"{prim}: {text}")
    return list(dict.fromkeys(problems))


def read_scene(
    stage_or_path,
    time: float | None = None,
    strict: bool = False,
    memory_check=None,
    max_texture_megapixels: float = DEFAULT_MAX_MEGAPIXELS,
) -> Scene:
    """The stage's meshes and lights as a Scene; texture images above ``max_texture_megapixels`` are not read
    (warprad.images).

    Composition problems are warnings, or with ``strict`` errors. ``memory_check(source,
    triangles)``, if given, is called with the triangles counted from faceVertexCounts alone,
    before any points or indices are read, to refuse a stage that would not fit
    (warprad.preflight.check_stage_memory).
    """
    stage = stage_or_path if isinstance(stage_or_path, Usd.Stage) else open_stage(stage_or_path)
    source = stage.GetRootLayer().realPath or stage.GetRootLayer().identifier
    time_code = Usd.TimeCode.Default() if time is None else Usd.TimeCode(time)
    problems = composition_problems(stage)
    if strict and problems:
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise WarpradError(source, f"composition error: {problems[0]}{more}")
    prototypes = _point_instancer_prototypes(stage)
    if memory_check is not None:
        memory_check(source, preflight.triangle_count(_meshes_to_count(stage, prototypes, time_code)))
    reader = _MeshReader(source, time_code, max_texture_megapixels)
    reader.up_axis = str(UsdGeom.GetStageUpAxis(stage))
    reader.warnings.extend(f"composition: {p} (the bake leaves out what it would bring in)" for p in problems)
    camera, dome, suns = None, None, []
    walk = iter(Usd.PrimRange(stage.GetPseudoRoot(), Usd.TraverseInstanceProxies()))
    for prim in walk:
        if prim.GetPath() in prototypes:
            walk.PruneChildren()  # drawn only where an instancer places them
        elif not _is_baked(prim, time_code):
            if prim.IsA(UsdGeom.Imageable):
                walk.PruneChildren()
        elif prim.IsA(UsdGeom.Mesh):
            reader.add(UsdGeom.Mesh(prim), instance_roots=_instance_roots(prim))
        elif prim.IsA(UsdGeom.PointInstancer):
            reader.add_point_instancer(UsdGeom.PointInstancer(prim))
            walk.PruneChildren()
        elif usd_lights.is_light(prim):
            dome = reader.add_light(prim, dome, suns)
        elif camera is None and prim.IsA(UsdGeom.Camera):
            camera = read_camera(UsdGeom.Camera(prim), reader.xform_cache, time_code)
    if not any(m.output != "light" for m in reader.meshes):
        raise WarpradError(source, "the stage has no visible meshes to bake")
    if reader.baked_triangles == 0:
        raise WarpradError(
            source, "the stage's meshes have no polygon of three or more vertices that is not a hole: nothing to bake"
        )
    baked = [m.source_prim or m.prim_path for m in reader.meshes if m.output != "light"]
    reader.warnings.extend(usd_lights.light_link_warnings(reader.lights, baked))
    scene = reader.finish()
    scene.meters_per_unit = float(UsdGeom.GetStageMetersPerUnit(stage))
    scene.up_axis = str(UsdGeom.GetStageUpAxis(stage))
    scene.camera = camera
    scene.source_path = source
    scene.input_layers = sorted({layer.realPath for layer in stage.GetUsedLayers() if layer.realPath})
    scene.dome_radiance, scene.distant_lights, scene.textured_domes = dome, suns, reader.textured_domes
    if not np.any(scene.face_emission > 0) and dome is None and not suns and not reader.textured_domes:
        scene.warnings.append("the stage has no emissive surface or light: the bake is black")
    return scene


def _meshes_to_count(stage, prototypes, time_code):
    """(UsdGeom.Mesh, time code, copies) for the memory estimate: every mesh as drawn, visible or not."""
    walk = iter(Usd.PrimRange(stage.GetPseudoRoot(), Usd.TraverseInstanceProxies()))
    for prim in walk:
        if prim.GetPath() in prototypes:
            walk.PruneChildren()
        elif prim.IsA(UsdGeom.Mesh):
            yield UsdGeom.Mesh(prim), time_code, 1
        elif prim.IsA(UsdGeom.PointInstancer):
            instancer = UsdGeom.PointInstancer(prim)
            targets = instancer.GetPrototypesRel().GetForwardedTargets()
            indices = np.asarray(instancer.GetProtoIndicesAttr().Get(time_code) or [], dtype=np.int64)
            uses = np.bincount(indices[(indices >= 0) & (indices < len(targets))], minlength=len(targets))
            for target, copies in zip(targets, uses):
                for inner in Usd.PrimRange(stage.GetPrimAtPath(target), Usd.TraverseInstanceProxies()):
                    if copies and inner.IsA(UsdGeom.Mesh):
                        yield UsdGeom.Mesh(inner), time_code, int(copies)
            walk.PruneChildren()


def _point_instancer_prototypes(stage) -> set:
    paths = set()
    for prim in Usd.PrimRange(stage.GetPseudoRoot(), Usd.TraverseInstanceProxies()):
        if prim.IsA(UsdGeom.PointInstancer):
            paths.update(UsdGeom.PointInstancer(prim).GetPrototypesRel().GetForwardedTargets())
    return paths


def _instance_roots(prim) -> tuple:
    if not prim.IsInstanceProxy():
        return ()
    roots, parent = [], prim.GetParent()
    while parent and not parent.IsPseudoRoot():
        if parent.IsInstance():
            roots.append(str(parent.GetPath()))
        parent = parent.GetParent()
    return tuple(reversed(roots))


def _is_baked(prim: Usd.Prim, time_code) -> bool:
    imageable = UsdGeom.Imageable(prim)
    if imageable.ComputeVisibility(time_code) == UsdGeom.Tokens.invisible:
        return False
    return imageable.ComputePurpose() in BAKED_PURPOSES


class _MeshReader:
    """Accumulates meshes into flat arrays, validating as it goes."""

    def __init__(self, source: str, time_code, max_texture_megapixels: float = DEFAULT_MAX_MEGAPIXELS):
        self.source = source
        self.time_code = time_code
        self.max_texture_megapixels = max_texture_megapixels
        self.up_axis = "Y"
        self.textured_domes: list[domes.TexturedDome] = []
        self.xform_cache = UsdGeom.XformCache(time_code)
        self.meshes: list[SourceMesh] = []
        self.points, self.triangles, self.triangle_face = [], [], []
        self.rho, self.emission, self.double_sided = [], [], []
        self.uvs, self.normals, self.textures = [], [], []
        self.warnings: list[str] = []
        self.materials = usd_materialx.MaterialReader(self.warnings, time_code, max_megapixels=max_texture_megapixels)
        self.lights: list[Usd.Prim] = []
        self.point_total = 0
        self.face_total = 0
        self.baked_triangles = 0  # of meshes, lights not counted

    def fail(self, prim_path, message):
        raise WarpradError(self.source, f"{prim_path}: {message}")

    def add(self, mesh: UsdGeom.Mesh, world=None, label=None, output="mesh", instance_roots=()):
        path = mesh.GetPath()
        points = np.asarray(mesh.GetPointsAttr().Get(self.time_code) or [], dtype=np.float64).reshape(-1, 3)
        counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(self.time_code) or [], dtype=np.int64)
        indices = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(self.time_code) or [], dtype=np.int64)
        if counts.size == 0:
            self.warnings.append(f"{path}: mesh has no faces, skipped")
            return
        if not np.all(np.isfinite(points)):
            self.fail(path, "points contain NaN or Inf")
        if np.any(counts < 0):
            first = int(np.argmax(counts < 0))
            self.fail(path, f"faceVertexCounts has a negative count ({int(counts[first])}) at face {first}")
        if counts.sum() != indices.size:
            self.fail(path, f"faceVertexCounts sum to {counts.sum()} but there are {indices.size} faceVertexIndices")
        if indices.size and (indices.min() < 0 or indices.max() >= len(points)):
            self.fail(path, f"faceVertexIndices out of range (mesh has {len(points)} points)")
        if world is None:
            world = np.array(self.xform_cache.GetLocalToWorldTransform(mesh.GetPrim()), dtype=np.float64)
        rho, emission, textures = read_face_materials(
            mesh, counts, indices, self.time_code, self.warnings, self.max_texture_megapixels, self.materials
        )
        try:
            rho = _clamp_rho(rho, path, self.warnings)
        except WarpradError as exc:
            raise WarpradError(self.source, exc.message) from None
        left_handed = mesh.GetOrientationAttr().Get(self.time_code) == UsdGeom.Tokens.leftHanded
        info = SourceMesh(
            label or str(path),
            self.face_total,
            len(counts),
            self.point_total,
            len(points),
            UsdGeom.PrimvarsAPI(mesh.GetPrim()).GetPrimvar("displayColor").IsIndexed(),
            output,
            tuple(instance_roots),
        )
        info.authored_coordinate_max = float(np.abs(points).max()) if points.size else 0.0
        if output == "instance":
            info.face_vertex_counts, info.face_vertex_indices, info.source_prim = counts, indices, str(path)
        self._append(
            info,
            points,
            world,
            counts,
            indices,
            left_handed,
            _hole_mask(mesh, counts, self.time_code),
            rho,
            self._check_emission(emission, path),
            bool(mesh.GetDoubleSidedAttr().Get(self.time_code)),
            mesh,
            textures,
        )

    def _append(
        self,
        info,
        points,
        world,
        counts,
        indices,
        left_handed,
        holes,
        rho,
        emission,
        double_sided,
        mesh=None,
        textures=(),
    ):
        points_world = _points_to_world(points, world)
        flip = left_handed != (np.linalg.det(world[:3, :3]) < 0)
        tris, tri_face, tri_fv = triangulate(points, counts, indices, flip, holes)
        uv_name = next((t.uv_primvar for _, _, t in textures), "st")
        self.uvs.append(
            (len(tris), _corner_values(mesh, uv_name, counts, indices, tri_face, tri_fv, 2, self.time_code))
        )
        normals = _corner_values(mesh, "normals", counts, indices, tri_face, tri_fv, 3, self.time_code)
        self.normals.append((len(tris), _to_world_normals(normals, world)))
        for kind, faces, texture in textures:
            self.textures.append((kind, faces + self.face_total, texture))
        self.meshes.append(info)
        self.points.append(points_world)
        self.triangles.append(tris + self.point_total)
        self.triangle_face.append(tri_face + self.face_total)
        self.rho.append(rho)
        self.emission.append(emission)
        self.double_sided.append(np.full(len(counts), double_sided))
        if info.output != "light":
            self.baked_triangles += len(tris)
            self._warn_degenerate(info.prim_path, points_world, tris, tri_face, len(counts))
        self.point_total += len(points)
        self.face_total += len(counts)

    def add_point_instancer(self, instancer: UsdGeom.PointInstancer):
        """Each instance of each prototype mesh becomes its own source mesh (baked apart)."""
        stage = instancer.GetPrim().GetStage()
        prototypes = instancer.GetPrototypesRel().GetForwardedTargets()
        transforms = instancer.ComputeInstanceTransformsAtTime(self.time_code, self.time_code)
        proto_indices = np.asarray(instancer.GetProtoIndicesAttr().Get(self.time_code) or [], dtype=np.int64)
        ids = np.arange(len(proto_indices))
        kept = instancer.ComputeMaskAtTime(self.time_code)
        ids = ids[np.asarray(kept, dtype=bool)] if kept else ids
        instancer_world = np.array(self.xform_cache.GetLocalToWorldTransform(instancer.GetPrim()), dtype=np.float64)
        base = str(instancer.GetPath())
        for instance, transform in zip(ids, transforms):
            proto = stage.GetPrimAtPath(prototypes[int(proto_indices[instance])])
            proto_world_inv = np.linalg.inv(
                np.array(self.xform_cache.GetLocalToWorldTransform(proto), dtype=np.float64)
            )
            for prim in Usd.PrimRange(proto, Usd.TraverseInstanceProxies()):
                if prim.IsA(UsdGeom.Mesh) and _is_baked(prim, self.time_code):
                    local = (
                        np.array(self.xform_cache.GetLocalToWorldTransform(prim), dtype=np.float64) @ proto_world_inv
                    )
                    world = local @ np.array(transform, dtype=np.float64) @ instancer_world
                    relative = str(prim.GetPath().MakeRelativePath(proto.GetPath().GetParentPath()))
                    self.add(UsdGeom.Mesh(prim), world, f"{base}/instance_{instance}/{relative}", "instance")
                    self.meshes[-1].instancer = base

    def add_light(self, prim, dome, suns):
        """Area lights become emitter meshes; returns the dome radiance (None without a dome)."""
        path = prim.GetPath()
        self.lights.append(prim)
        handled = domes.HANDLED_ATTRIBUTES if domes.is_dome(prim) else ()
        for name in usd_lights.ignored_attributes(prim):
            if name not in handled:
                self.warnings.append(f"{path}: '{name}' is not honoured by radiosity and is ignored")
        world = np.array(self.xform_cache.GetLocalToWorldTransform(prim), dtype=np.float64)
        try:
            usd_lights.check_light_inputs(prim, self.time_code)
        except ValueError as exc:
            self.fail(path, str(exc))
        radiance = self._check_radiance(usd_lights.light_radiance(prim, self.time_code), path)
        if domes.is_dome(prim):
            textured = domes.read_textured_dome(
                prim, world, self.up_axis, radiance, self.time_code, self.warnings, self.max_texture_megapixels
            )
            if textured is not None:
                self.textured_domes.append(textured)
                return dome
            return radiance if dome is None else self._check_radiance(dome + radiance, path)
        if prim.IsA(UsdLux.DistantLight):
            sun = usd_lights.distant_light(prim, world, self.time_code)
            self._check_radiance(sun.irradiance, path)
            suns.append(sun)
            return dome
        if prim.IsA(UsdLux.PortalLight):
            # A portal guides a renderer's sampling of the dome (UsdLux); the sky rays see the whole
            # dome, so the answer is the one portals converge to, and there is nothing to read.
            return dome
        if not any(prim.IsA(t) for t in usd_lights.AREA_LIGHTS):
            self.warnings.append(f"{path}: light type {prim.GetTypeName()} is not supported and is ignored")
            return dome
        points, counts, indices = usd_lights.area_light_polygons(prim, self.time_code)
        if usd_lights.normalize_enabled(prim, self.time_code):
            radiance = radiance / max(usd_lights.polygon_area(points @ world[:3, :3], counts, indices), 1e-300)
            self._check_radiance(radiance, path)
        info = SourceMesh(str(path), self.face_total, len(counts), self.point_total, len(points), output="light")
        self._append(
            info,
            points,
            world,
            counts,
            indices,
            False,
            None,
            np.zeros((len(counts), 3)),
            self._check_emission(np.tile(radiance, (len(counts), 1)), path),
            False,
        )
        return dome

    def _warn_degenerate(self, path, points, tris, tri_face, face_count):
        columns = np.ascontiguousarray(points.T)  # (3, P): each coordinate contiguous
        area = _triangle_areas(columns, tris)
        extent = np.ptp(columns, axis=1).max() if len(points) else 0.0
        face_area = np.bincount(tri_face, weights=area, minlength=face_count)
        flat = int(np.count_nonzero(face_area <= 1e-12 * extent**2))
        if flat:
            self.warnings.append(f"{path}: {flat} face(s) have zero area; they get values but exchange no light")
        if not winding_consistent(points, tris):
            self.warnings.append(
                f"{path}: neighbouring faces wind in opposite directions (flipped normals?); "
                "each face is lit on its front side only"
            )

    def _check_emission(self, emission, path):
        if not np.all(np.isfinite(emission)) or np.any(emission < 0):
            self.fail(path, "emissiveColor must be finite and >= 0")
        if np.any(emission > MAX_RADIANCE):
            self.fail(
                path,
                f"emission {emission.max():.3g} is above {MAX_RADIANCE:.3g}, where the radiosity "
                "(up to emission / (1 - 0.999)) would overflow the float32 outputs",
            )
        return emission

    def _check_radiance(self, radiance, path):
        """A light's radiance (or a sun's irradiance) must be finite, >= 0 and within MAX_RADIANCE."""
        with np.errstate(invalid="ignore"):
            if not np.all(np.isfinite(radiance)) or np.any(radiance > MAX_RADIANCE):
                self.fail(
                    path,
                    f"the light's radiance (intensity x 2^exposure x color) is {_show_rgb(radiance)}, "
                    f"not finite or above {MAX_RADIANCE:.3g}, where the radiosity would overflow the "
                    "float32 outputs",
                )
            if np.any(radiance < 0):
                self.fail(path, f"the light's radiance is negative ({_show_rgb(radiance)})")
        return radiance

    def finish(self) -> Scene:
        return Scene(
            meshes=self.meshes,
            points=np.concatenate(self.points),
            triangles=np.concatenate(self.triangles),
            triangle_face=np.concatenate(self.triangle_face),
            face_rho=np.concatenate(self.rho),
            face_emission=np.concatenate(self.emission),
            face_double_sided=np.concatenate(self.double_sided),
            triangle_uv=_joined_corner_values(self.uvs, 2),
            triangle_normal=_joined_corner_values(self.normals, 3),
            textures=self.textures,
            warnings=self.warnings,
        )


def _points_to_world(points, world) -> np.ndarray:
    """``points @ world[:3, :3] + world[3, :3]``: (P, 3) row vectors through a row-vector transform."""
    linear, offset = world[:3, :3], world[3, :3]
    # Through a diagonal linear part (translations, scales, mirrors) each coordinate is one product plus exact
    # zeros: the number the matrix product forms in whatever order it sums, without BLAS. Only a zero's sign
    # can differ before the offset is added, and adding it makes that +0.0 unless the offset is -0.0.
    diagonal = np.diag(linear)
    if (
        np.all(linear == np.diag(diagonal))
        and np.all(np.isfinite(world))
        and np.all(np.isfinite(points))
        and not np.any(np.signbit(offset) & (offset == 0))
    ):
        return points * diagonal + offset
    return points @ linear + offset


def winding_consistent(points, tris) -> bool:
    """Whether every edge that exactly two triangles share is run in opposite directions by them, points
    welded where their coordinates agree to 1e-8 (rounded, as trimesh's ``merge_vertices`` and
    ``is_winding_consistent`` judge it). Edges of one or of three and more triangles are not judged;
    no points at all is inconsistent, as trimesh's empty mesh is."""
    if len(points) == 0:
        return False
    if len(tris) == 0:
        return True
    columns = np.ascontiguousarray(np.asarray(points, dtype=np.float64).T)  # (3, P): each coordinate contiguous
    with np.errstate(invalid="ignore"):  # rounded to int64, which huge coordinates overflow
        rounded = (columns * 1e8).round().astype(np.int64)
    order = np.lexsort(rounded[::-1])
    rounded = np.take(rounded, order, axis=1)
    x, y, z = (axis[1:] != axis[:-1] for axis in rounded)
    changes = x | y | z
    welded = np.empty(len(points), dtype=np.int64)
    welded[order] = np.concatenate([[0], np.cumsum(changes)])
    corners = welded[tris]
    start = corners.reshape(-1)
    end = np.empty_like(start)  # each corner's next in its triangle
    end[:-1], end[2::3] = start[1:], start[::3]
    # One int64 per directed edge: its unordered pair, then 1 where it runs from the higher point.
    count = int(welded.max()) + 1
    backwards = start > end
    edge = np.minimum(start, end)
    edge *= count
    edge += np.maximum(start, end, out=end)
    edge *= 2
    edge += backwards
    edge.sort()
    # Sorted, an edge that two triangles run the same way is two equal neighbours; it is judged where no
    # third triangle shares its pair (the edges either side are of other pairs), and where it joins two points.
    pair = np.right_shift(edge, 1, out=end)
    same_pair = np.zeros(len(edge) + 1, dtype=bool)  # [k]: edges k - 1 and k share their pair
    np.equal(pair[1:], pair[:-1], out=same_pair[1:-1])
    twice = np.flatnonzero(edge[1:] == edge[:-1])
    pair = pair[twice]
    return not np.any(~same_pair[twice] & ~same_pair[twice + 2] & (pair // count != pair % count))


def _triangle_areas(columns, tris) -> np.ndarray:
    """(T,) area of each triangle, half the length of the cross product of its edges from the first corner
    (``columns``: the points as (3, P))."""
    area = np.empty(len(tris))
    for lo in range(0, len(tris), 65536):  # in chunks: whole-mesh temporaries fault their pages in
        (ax, bx, cx), (ay, by, cy), (az, bz, cz) = np.take(columns, tris[lo : lo + 65536].T, axis=1)
        ux, uy, uz, vx, vy, vz = bx - ax, by - ay, bz - az, cx - ax, cy - ay, cz - az
        nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
        area[lo : lo + 65536] = 0.5 * np.sqrt(nx * nx + ny * ny + nz * nz)
    return area


def _show_rgb(values) -> str:
    return "(" + ", ".join(f"{v:.3g}" for v in np.asarray(values, dtype=np.float64).reshape(-1)) + ")"


def _hole_mask(mesh, counts, time_code) -> np.ndarray:
    holes = np.asarray(mesh.GetHoleIndicesAttr().Get(time_code) or [], dtype=np.int64)
    mask = np.zeros(len(counts), dtype=bool)
    mask[holes[(holes >= 0) & (holes < len(counts))]] = True
    return mask


def triangulate(points, counts, indices, flip: bool, hole_mask=None):
    """Fan-triangulate convex polygons (as Hydra does) and ear-clip concave ones.

    A fan folds over itself on a concave polygon (an L-shaped floor), covering area
    outside it twice and leaving part of it bare; mapbox_earcut cuts those in the
    polygon's plane (its Newell normal) instead. Same returns as fan_triangulate.
    """
    tris, face, fv = fan_triangulate(counts, indices, flip, hole_mask)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    concave = np.flatnonzero(_concave_faces(points, counts, starts, indices, hole_mask))
    if concave.size == 0:
        return tris, face, fv
    keep = ~np.isin(face, concave)
    cut = [_ear_clip(points[indices[starts[f] : starts[f] + counts[f]]], flip) + starts[f] for f in concave]
    fv = np.concatenate([fv[keep]] + cut)
    face = np.concatenate([face[keep]] + [np.full(len(c), f) for c, f in zip(cut, concave)])
    order = np.argsort(face, kind="stable")  # triangles stay grouped by face, in face order
    return indices[fv[order]].astype(np.int64), face[order].astype(np.int64), fv[order].astype(np.int64)


def _concave_faces(points, counts, starts, indices, hole_mask=None) -> np.ndarray:
    """(F,) True for polygons with a corner turning against their Newell normal (``starts``: each face's first
    face-vertex)."""
    concave = np.zeros(len(counts), dtype=bool)
    polygons = counts > 3
    if hole_mask is not None:
        polygons &= ~hole_mask
    quads = np.flatnonzero(polygons & (counts == 4))
    others = np.flatnonzero(polygons & (counts > 4))
    if quads.size == 0 and others.size == 0:
        return concave
    columns = np.ascontiguousarray(points.T)  # (3, P): each coordinate contiguous
    # In chunks: whole-mesh temporaries cost more in page faults than the arithmetic itself.
    for chunk in _chunks(quads, 16384):
        concave[chunk] = _quad_turns_against_normal(columns, indices, starts[chunk])
    for chunk in _chunks(others, 65536):
        concave[chunk] = _turns_against_normal(columns, indices, starts[chunk], counts[chunk])
    return concave


def _chunks(items, size):
    """``items`` in consecutive pieces of at most ``size``."""
    return (items[i : i + size] for i in range(0, len(items), size))


def _quad_turns_against_normal(columns, indices, starts) -> np.ndarray:
    """_turns_against_normal for quads (``columns``: the points as (3, P)), coordinate by coordinate in
    (4 corners, quads) arrays. Each turn and scale is formed from the same products, summed in the same order
    (corner by corner for the Newell normal, x + y + z for dot products), so it is the same number (a zero's
    sign aside, which the comparison does not see) and the same quads are concave."""
    x, y, z = np.take(columns, indices[np.arange(4)[:, None] + starts], axis=1)
    x_next, y_next, z_next = (np.roll(v, -1, axis=0) for v in (x, y, z))
    nx, ny, nz = (  # the Newell normal
        c[0] + c[1] + c[2] + c[3] for c in (y * z_next - z * y_next, z * x_next - x * z_next, x * y_next - y * x_next)
    )
    out_x, out_y, out_z = x_next - x, y_next - y, z_next - z  # the edge leaving each corner
    in_x, in_y, in_z = (np.roll(v, 1, axis=0) for v in (out_x, out_y, out_z))  # and the edge arriving
    turn = (in_y * out_z - in_z * out_y) * nx + (in_z * out_x - in_x * out_z) * ny + (in_x * out_y - in_y * out_x) * nz
    scale = np.sqrt(
        (in_x * in_x + in_y * in_y + in_z * in_z)
        * (out_x * out_x + out_y * out_y + out_z * out_z)
        * (nx * nx + ny * ny + nz * nz)
    )
    return np.any(turn < -1e-9 * scale, axis=0)


def _turns_against_normal(columns, indices, starts, size) -> np.ndarray:
    """(faces,) True where a corner of the polygon turns against its Newell normal (``columns``: the points
    as (3, P); ``starts``, ``size``: each face's first face-vertex and corner count)."""
    face = np.repeat(np.arange(len(size)), size)
    first = np.cumsum(size) - size  # each face's first corner
    at = np.arange(size.sum())
    p = np.take(columns, indices[at + np.repeat(starts - first, size)], axis=1)  # (3, corners)
    following, preceding = at + 1, at - 1
    following[first + size - 1], preceding[first] = first, first + size - 1
    p_next, p_prev = np.take(p, following, axis=1), np.take(p, preceding, axis=1)
    newell = np.stack([np.bincount(face, weights=c, minlength=len(size)) for c in _cross(p, p_next)])[:, face]
    turn = (_cross(p - p_prev, p_next - p) * newell).sum(axis=0)
    scale = np.sqrt(((p - p_prev) ** 2).sum(axis=0) * ((p_next - p) ** 2).sum(axis=0) * (newell**2).sum(axis=0))
    return np.bincount(face, weights=turn < -1e-9 * scale, minlength=len(size)) > 0


def _cross(a, b):
    """Cross products of (3, n) column vectors (NumPy's cross is slow on long arrays)."""
    return np.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _ear_clip(polygon: np.ndarray, flip: bool) -> np.ndarray:
    """(t, 3) corner positions within ``polygon`` (its points in order), wound as its fan would be."""
    centred = polygon - polygon.mean(axis=0)
    normal = np.cross(centred, np.roll(centred, -1, axis=0)).sum(axis=0)
    normal /= np.linalg.norm(normal)
    e1 = np.linalg.svd(centred - np.outer(centred @ normal, normal))[2][0]
    flat = np.stack([centred @ e1, centred @ np.cross(normal, e1)], axis=1)
    tri = (
        mapbox_earcut.triangulate_float64(flat, np.array([len(polygon)], dtype=np.uint32))
        .reshape(-1, 3)
        .astype(np.int64)
    )
    a, b, c = flat[tri[:, 0]], flat[tri[:, 1]], flat[tri[:, 2]]
    clockwise = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]) < 0
    tri[clockwise] = tri[clockwise][:, ::-1]  # counter-clockwise about the normal, as the listed order is
    return tri[:, ::-1] if flip else tri


def fan_triangulate(counts, indices, flip: bool, hole_mask=None):
    """Fan-triangulate polygons (as Hydra does).

    Returns (triangles as point indices, source face per triangle, triangle
    corners as positions in the face-vertex list, for faceVarying primvars).

    Faces with fewer than 3 vertices and hole faces produce no triangle.
    """
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    tri_count = np.maximum(counts - 2, 0)
    if hole_mask is not None:
        tri_count[hole_mask] = 0
    face = np.repeat(np.arange(len(counts)), tri_count)
    k = np.arange(tri_count.sum()) - np.repeat(np.cumsum(tri_count) - tri_count, tri_count)
    base = starts[face]
    fv = np.stack([base, base + k + 2, base + k + 1] if flip else [base, base + k + 1, base + k + 2], axis=1)
    return indices[fv].astype(np.int64, copy=False), face.astype(np.int64, copy=False), fv.astype(np.int64, copy=False)


def _clamp_rho(rho, path, warnings):
    """Refuse reflectance outside [0, 1]; clamp [MAX_RHO, 1] (e.g. authored white) with a warning."""
    if not np.all(np.isfinite(rho)) or np.any(rho < 0) or np.any(rho > 1):
        raise WarpradError(None, f"{path}: reflectance (diffuseColor or displayColor) must be within [0, 1]")
    if np.any(rho > MAX_RHO):
        warnings.append(f"{path}: reflectance above {MAX_RHO} clamped to {MAX_RHO} (rho = 1 never converges)")
    return np.minimum(rho, MAX_RHO)


def read_face_materials(
    mesh: UsdGeom.Mesh,
    counts,
    indices,
    time_code,
    warnings,
    max_texture_megapixels=DEFAULT_MAX_MEGAPIXELS,
    materials=None,
):
    """Per-face (rho, emission), each (F, 3) float64, and the textures bound to faces.

    Textures are (kind "rho" or "emission", local face indices, Texture); the
    per-face arrays then hold the texture's mean as a fallback. Bindings are
    resolved for the ``full`` purpose (falling back to all-purpose), as a final
    render does; the material's ``mtlx`` surface wins over its universal one.
    ``materials`` (a :class:`usd_materialx.MaterialReader`) carries what is read
    once per stage; a fresh one when None.
    """
    face_count = len(counts)
    if materials is None:
        materials = usd_materialx.MaterialReader(warnings, time_code, max_megapixels=max_texture_megapixels)
    materials.stage = mesh.GetPrim().GetStage()
    rho = np.tile(np.asarray(DEFAULT_RHO, dtype=np.float64), (face_count, 1))
    display = _primvar_per_face(mesh, "displayColor", counts, indices, time_code)
    if display is not None and display.shape[1] == 3:
        rho[:] = display
    emission = np.zeros((face_count, 3), dtype=np.float64)
    textures = []
    per_face = lambda name: _primvar_per_face(mesh, name, counts, indices, time_code)  # noqa: E731
    binding = UsdShade.MaterialBindingAPI(mesh.GetPrim())
    everything = np.arange(face_count)
    bound = _bound_material(binding)
    _apply_material(*bound, everything, rho, emission, textures, time_code, warnings, materials, per_face)
    for subset in binding.GetMaterialBindSubsets():
        faces = np.asarray(subset.GetIndicesAttr().Get(time_code) or [], dtype=np.int64)
        faces = faces[(faces >= 0) & (faces < face_count)]
        bound = _bound_material(UsdShade.MaterialBindingAPI(subset.GetPrim()))
        textures = [(k, np.setdiff1d(f, faces), t) for k, f, t in textures]
        _apply_material(*bound, faces, rho, emission, textures, time_code, warnings, materials, per_face)
    textures = [t for t in textures if len(t[1])]
    textures = _clamp_reflectance_textures(mesh.GetPath(), rho, textures, warnings, materials.clipped_textures)
    return rho, emission, textures


def _clamp_reflectance_textures(path, rho, textures, warnings, checked):
    """Reflectance textures with their texels clipped to [0, 1], one warning per texture that needed it.

    A float EXR or a wide-gamut primary converted to lin_rec709 can store texels outside [0, 1];
    a surface cannot reflect more than it receives, so each texel is clipped before lookups and
    means (the faces' fallback is the clipped image's mean), as authored white is clipped to MAX_RHO.
    Returns the texture list with those textures replaced. ``checked`` (per stage: a texture read
    once serves every mesh its material is bound to) holds id(texture) -> (texture, the texture to
    use, its clipped mean or None where nothing was clipped)."""
    out = []
    for kind, faces, texture in textures:
        if kind == "rho":
            if id(texture) not in checked:
                checked[id(texture)] = (texture, *_clipped_texture(path, texture, warnings))
            _, texture, mean = checked[id(texture)]
            if mean is not None:
                rho[faces] = mean
        out.append((kind, faces, texture))
    return out


def _clipped_texture(path, texture, warnings):
    """(texture with its texels clipped to [0, 1], its mean) or (texture, None) where all are inside."""
    texels = texture.image[..., texture.channels]
    low, high = float(texels.min(initial=0.0)), float(texels.max(initial=0.0))
    if low >= 0.0 and high <= 1.0:
        return texture, None
    # An 8-bit white decoded from sRGB lands just above 1 (OCIO rounding): clipped, not reported.
    if high > 1.0 + TEXEL_ROUNDING or low < -TEXEL_ROUNDING:
        warnings.append(
            f"{path}: diffuse texture {texture.path} has texels in [{low:.4g}, {high:.4g}], outside [0, 1]; "
            "clipped to [0, 1]"
        )
    image = texture.image.copy()
    image[..., texture.channels] = np.clip(texels, 0.0, 1.0)
    return replace(texture, image=image), image[..., texture.channels].reshape(-1, 3).mean(axis=0, dtype=np.float64)


def _bound_material(binding):
    """(material or an invalid one, the path the binding targets or None)."""
    material, relationship = binding.ComputeBoundMaterial(UsdShade.Tokens.full)
    targets = relationship.GetTargets() if relationship else []
    return material, (targets[0] if targets else None)


def _apply_material(material, target, faces, rho, emission, textures, time_code, warnings, materials, per_face):
    if not material and target is None:
        return
    surface = None
    for render_context in ("mtlx", "") if material else ():  # MaterialX first, then the universal surface
        shader = material.ComputeSurfaceSource(render_context)[0]
        if shader and shader.GetIdAttr().Get() == "UsdPreviewSurface":
            _apply_preview_surface(shader, faces, rho, emission, textures, time_code, warnings, per_face, materials)
            return
        surface = materials.usd_surface(material, shader, per_face) if shader else None
        if surface is not None:
            break
    if not material:
        surface = materials.document_surface(materials.stage, target, per_face)
    if surface is None:
        key = str(target or material.GetPath())
        what = "no UsdPreviewSurface or MaterialX surface" if material else f"binds {target}, not on the stage"
        materials.warn(key, f"{key}: {what}; using displayColor or default")
        return
    for kind, value, texture, out in (
        ("rho", surface.rho, surface.rho_texture, rho),
        ("emission", surface.emission, surface.emission_texture, emission),
    ):
        if value is None:
            continue  # the material could not be read: displayColor or default stay
        out[faces] = value[faces] if value.ndim == 2 else value
        if texture is not None:
            textures.append((kind, np.asarray(faces), texture))


def _apply_preview_surface(shader, faces, rho, emission, textures, time_code, warnings, per_face, materials):
    for kind, name, default, target in (
        ("rho", "diffuseColor", DEFAULT_RHO, rho),
        ("emission", "emissiveColor", (0.0, 0.0, 0.0), emission),
    ):
        target[faces] = _shader_color(shader, name, default, time_code)
        shader_input = shader.GetInput(name)
        primvar = usd_textures.connected_primvar(shader_input, per_face, time_code) if shader_input else None
        if primvar is not None:
            target[faces] = primvar[faces] if primvar.ndim == 2 else primvar
            continue
        if not shader_input:
            continue
        # A material bound to many meshes reads its images once (and holds them once).
        key = str(shader_input.GetAttr().GetPath())
        if key not in materials.preview_textures:
            texture = usd_textures.connected_texture(shader_input, time_code, warnings, materials.max_megapixels)
            mean = None
            if texture is not None:
                mean = np.clip(
                    texture.image[..., texture.channels].reshape(-1, 3).mean(axis=0, dtype=np.float64), 0, None
                )
            materials.preview_textures[key] = (texture, mean)
        texture, mean = materials.preview_textures[key]
        if texture is not None:
            target[faces] = mean
            textures.append((kind, np.asarray(faces), texture))


def _shader_color(shader, name, default, time_code):
    """The input's value, following connections to material interface inputs."""
    shader_input = shader.GetInput(name)
    if not shader_input:
        return np.asarray(default, dtype=np.float64)
    value = shader_input.Get(time_code)
    for attr in shader_input.GetValueProducingAttributes():
        if UsdShade.Utils.GetType(attr.GetName()) == UsdShade.AttributeType.Input:
            value = attr.Get(time_code)
    if value is None:
        return np.asarray(default, dtype=np.float64)
    return np.asarray(value, dtype=np.float64).reshape(3)


def _joined_corner_values(parts, dim):
    """The meshes' (T, 3, dim) corner values in one array, NaN for a mesh without them (``parts``: (triangles,
    values or None) per mesh); None where no mesh has them, so a stage without UVs or normals holds no
    per-corner array."""
    if all(values is None for _, values in parts):
        return None
    return np.concatenate([np.full((count, 3, dim), np.nan) if values is None else values for count, values in parts])


def _corner_values(mesh, name, counts, indices, tri_face, tri_fv, dim, time_code):
    """(T, 3, dim) values of a primvar (or the normals attribute) at triangle corners; None if absent."""
    if mesh is None:
        return None
    primvar = UsdGeom.PrimvarsAPI(mesh.GetPrim()).GetPrimvar(name)
    if primvar and primvar.HasValue():
        values, interp = primvar.ComputeFlattened(time_code), primvar.GetInterpolation()
    elif name == "normals" and mesh.GetNormalsAttr().HasValue():
        values, interp = mesh.GetNormalsAttr().Get(time_code), mesh.GetNormalsInterpolation()
    else:
        return None
    values = np.asarray(values, dtype=np.float64).reshape(-1, dim) if values is not None else np.zeros((0, dim))
    if interp in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying) and indices.size and len(values) > indices.max():
        return values[indices[tri_fv]]
    if interp == UsdGeom.Tokens.faceVarying and len(values) == indices.size:
        return values[tri_fv]
    if interp == UsdGeom.Tokens.uniform and len(values) == len(counts):
        return np.repeat(values[tri_face][:, None], 3, axis=1)
    if interp == UsdGeom.Tokens.constant and len(values) >= 1:
        return np.broadcast_to(values[0], (len(tri_face), 3, dim)).copy()
    return None


def _to_world_normals(normals, world):
    """Normals transform by the inverse transpose of the linear part (row vectors: n @ inv(M)^T)."""
    if normals is None:  # no authored normals: nothing to transform
        return None
    n = normals.reshape(-1, 3) @ np.linalg.inv(world[:3, :3]).T
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.full_like(n, np.nan), where=length > 0).reshape(normals.shape)


def _primvar_per_face(mesh, name, counts, indices, time_code):
    """(F, k) per-face values of a primvar: corner values averaged over each face; None if absent or malformed."""
    primvar = UsdGeom.PrimvarsAPI(mesh.GetPrim()).GetPrimvar(name)
    if not primvar or not primvar.HasValue():
        return None
    values = primvar.ComputeFlattened(time_code)
    if values is None or len(values) == 0:
        return None
    values = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    interp = primvar.GetInterpolation()
    face_of_corner = np.repeat(np.arange(len(counts)), counts)
    if interp == UsdGeom.Tokens.constant or len(values) == 1:
        return np.tile(values[0], (len(counts), 1))
    if interp == UsdGeom.Tokens.uniform and len(values) == len(counts):
        return values
    if interp in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying) and indices.size and len(values) > indices.max():
        return _mean_per_face(values[indices], face_of_corner, len(counts))
    if interp == UsdGeom.Tokens.faceVarying and len(values) == indices.size:
        return _mean_per_face(values, face_of_corner, len(counts))
    return None


def _mean_per_face(corner_values, face_of_corner, face_count):
    sums = np.zeros((face_count, corner_values.shape[1]))
    np.add.at(sums, face_of_corner, corner_values)
    return sums / np.maximum(np.bincount(face_of_corner, minlength=face_count), 1)[:, None]


def read_camera(camera: UsdGeom.Camera, xform_cache, time_code) -> Camera:
    """A pinhole from the camera's world transform; USD cameras look down local -Z."""
    gf = camera.GetCamera(time_code)
    world = np.array(xform_cache.GetLocalToWorldTransform(camera.GetPrim()), dtype=np.float64)
    right, up, back = (_unit(world[i, :3]) for i in range(3))
    focal = gf.focalLength
    return Camera(
        position=world[3, :3].copy(),
        forward=-back,
        up=up,
        right=right,
        tan_half_width=0.5 * gf.horizontalAperture / focal,
        tan_half_height=0.5 * gf.verticalAperture / focal,
        prim_path=str(camera.GetPath()),
    )


def _unit(v):
    return v / np.linalg.norm(v)
