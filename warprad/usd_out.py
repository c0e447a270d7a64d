"""Write the bake as a non-destructive USD layer (and the PNG preview).

The layer sublayers the input by relative path and holds only ``over``s on the
input's mesh prims (plus the de-instancing below): ``primvars:radiosity`` (color3f[], uniform, one value per
source face, outgoing radiance in the units of ``emissiveColor``), its sampling
noise ``primvars:radiosityNoise`` (color3f[], uniform, warprad.noise) and
``primvars:displayColor`` (color3f[], vertex, Cohen-Greenberg vertex radiosity
times the display scale, clipped to [0, 1], linear). With ``refined_mesh`` the
welded patch mesh of every source mesh is written under ``/WarpradRefined``
in world space with the same primvars per patch, the source's UVs (``primvars:st``)
and authored normals interpolated per patch corner (faceVarying), and the
source meshes are made
invisible in this layer so viewers show the finer bake.

Instances: an instance proxy's bake is its own, so every instance root above a
baked proxy gets ``instanceable = false`` in this layer and the overs land on
the now-real prims. Each PointInstancer instance is written as its own
world-space Mesh under ``/WarpradInstances`` (customData names the prototype
mesh and the instancer) and the PointInstancer is made invisible. UsdLux
lights get no primvars. The layer, the preview and the form factors of a bake are
written as one transaction (warprad.files): each to a temporary beside its target,
all renamed into place once all are written, or none.
"""

import os
import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from PIL import Image
from pxr import Sdf, Vt

from . import __version__
from .errors import WarpradError
from .files import OutputTransaction, check_outputs
from .images import WORKING_COLOR_SPACE
from .patches import corner_attribute

RADIOSITY_DOC = (
    "warprad baked radiosity: outgoing radiance per face, area-weighted mean over its patches, "
    "in the units of UsdPreviewSurface emissiveColor (a face emitting E with no incoming light reads E)."
)
NOISE_DOC = (
    "warprad sampling noise of primvars:radiosity per face: the standard error of independent rays "
    "(warprad.noise; 1 sigma, radiance), an upper estimate for the default Sobol rays."
)
DISPLAY_DOC = (
    "warprad vertex radiosity (Cohen-Greenberg) for display: linear radiance x {scale:.6g} "
    "(the layer's customLayerData warprad.display_scale), clipped to [0, 1]."
)
REFINED_ROOT = "/WarpradRefined"
INSTANCES_ROOT = "/WarpradInstances"


def output_targets(output_path, preview_path=None, form_factors_path=None, source_path=None, input_layers=()) -> dict:
    """Check a bake's outputs (warprad.files): ``{label: OutputTarget}``."""
    paths = {"output": output_path, "preview": preview_path, "form factors": form_factors_path}
    return check_outputs(paths, source_path, input_layers)


def write_outputs(
    result, output_path, preview_path=None, refined_mesh=False, resolution=512, form_factors_path=None
) -> dict:
    """Render the preview and write the layer, the PNG and the form factors as one transaction: all of
    them or none (warprad.files). Returns their times in seconds (``preview``, ``write``); the layer's
    metadata holds the bake's times and the preview's."""
    import time

    from .preview import render_preview

    scene = result.scene
    targets = output_targets(output_path, preview_path, form_factors_path, scene.source_path, scene.input_layers)
    start = time.perf_counter()
    image = render_preview(result, resolution) if preview_path is not None else None
    timings_s = {"preview": time.perf_counter() - start}
    start = time.perf_counter()
    text = build_layer(result, output_path, refined_mesh, timings_s).ExportToString()
    with OutputTransaction() as transaction:
        transaction.add(targets["output"], lambda f: f.write(text.encode()))
        if image is not None:
            transaction.add(targets["preview"], lambda f: Image.fromarray(image).save(f, format="PNG"))
        if form_factors_path is not None:
            npz = result.form_factors_npz()
            transaction.add(targets["form factors"], lambda f: f.write(npz))
        transaction.commit()
    timings_s["write"] = time.perf_counter() - start
    return timings_s


def build_layer(result, output_path, refined_mesh=False, output_timings_s=None) -> Sdf.Layer:
    scene = result.scene
    source = scene.source_path
    if not source or not Path(source).is_file():
        raise WarpradError(source, "the stage is not saved to a file, so the output cannot sublayer it")
    layer = Sdf.Layer.CreateAnonymous(".usda")
    layer.subLayerPaths.append(
        Path(os.path.relpath(Path(source).resolve(), Path(output_path).resolve().parent)).as_posix()
    )
    _copy_stage_metadata(_source_metadata(source), layer)
    display = np.clip(result.point_radiosity * result.display_scale, 0.0, 1.0)
    for mesh in scene.meshes:
        if mesh.output == "light":
            continue
        spec = (
            _instance_spec(layer, mesh, scene)
            if mesh.output == "instance"
            else Sdf.CreatePrimInLayer(layer, mesh.prim_path)
        )
        faces = slice(mesh.first_face, mesh.first_face + mesh.face_count)
        _color_primvar(spec, "radiosity", result.face_radiosity[faces], "uniform", RADIOSITY_DOC)
        if result.face_noise is not None:
            _color_primvar(spec, "radiosityNoise", result.face_noise[faces], "uniform", NOISE_DOC)
        points = slice(mesh.first_point, mesh.first_point + mesh.point_count)
        _color_primvar(spec, "displayColor", display[points], "vertex", DISPLAY_DOC.format(scale=result.display_scale))
        if mesh.display_color_indexed and mesh.output == "mesh":
            indices = Sdf.AttributeSpec(spec, "primvars:displayColor:indices", Sdf.ValueTypeNames.IntArray)
            indices.default = Sdf.ValueBlock()
        if refined_mesh:
            _token_attr(spec, "visibility", "invisible")
    _deinstance(layer, scene.meshes)
    if refined_mesh:
        _write_refined_meshes(layer, result, display_scale=result.display_scale)
    layer.customLayerData = {"warprad": _metadata(result, output_timings_s)}
    return layer


def _instance_spec(layer, mesh, scene):
    """A world-space Mesh for one PointInstancer instance, under INSTANCES_ROOT."""
    _scope(layer, INSTANCES_ROOT)
    spec = Sdf.CreatePrimInLayer(layer, f"{INSTANCES_ROOT}/{_prim_name(mesh.prim_path)}")
    spec.specifier = Sdf.SpecifierDef
    spec.typeName = "Mesh"
    points = scene.points[mesh.first_point : mesh.first_point + mesh.point_count]
    _array_attr(spec, "points", Sdf.ValueTypeNames.Point3fArray, Vt.Vec3fArray.FromNumpy(points.astype(np.float32)))
    _array_attr(
        spec,
        "faceVertexCounts",
        Sdf.ValueTypeNames.IntArray,
        Vt.IntArray.FromNumpy(mesh.face_vertex_counts.astype(np.int32)),
    )
    _array_attr(
        spec,
        "faceVertexIndices",
        Sdf.ValueTypeNames.IntArray,
        Vt.IntArray.FromNumpy(mesh.face_vertex_indices.astype(np.int32)),
    )
    _token_attr(spec, "subdivisionScheme", "none")
    spec.SetInfo("customData", {"warprad_source_prim": mesh.source_prim, "warprad_instancer": mesh.instancer})
    return spec


def _deinstance(layer, meshes):
    """Instances lit differently cannot share a bake: make instance roots plain prims
    (their proxies' overs then apply) and hide PointInstancers whose instances
    were written out as meshes."""
    for root in sorted({r for m in meshes for r in m.instance_roots}):
        Sdf.CreatePrimInLayer(layer, root).SetInfo("instanceable", False)
    for instancer in sorted({m.instancer for m in meshes if m.instancer}):
        _token_attr(Sdf.CreatePrimInLayer(layer, instancer), "visibility", "invisible")


def _scope(layer, path):
    spec = layer.GetPrimAtPath(path) or Sdf.CreatePrimInLayer(layer, path)
    spec.specifier = Sdf.SpecifierDef
    spec.typeName = "Scope"
    return spec


def _source_metadata(source) -> Sdf.Layer:
    """The source layer where it is open (its metadata as held in memory), else a layer of the file's metadata
    alone: the copy reads nothing else, so the file's prims (all of a dense stage's geometry) are not parsed again."""
    return Sdf.Layer.Find(source) or Sdf.Layer.OpenAsAnonymous(source, metadataOnly=True)


def _copy_stage_metadata(source_layer, layer):
    if source_layer is None:
        return
    for key in (
        "defaultPrim",
        "metersPerUnit",
        "upAxis",
        "startTimeCode",
        "endTimeCode",
        "timeCodesPerSecond",
        "framesPerSecond",
    ):
        if source_layer.pseudoRoot.HasInfo(key):
            layer.pseudoRoot.SetInfo(key, source_layer.pseudoRoot.GetInfo(key))


def _color_primvar(spec, name, values, interpolation, doc):
    attr = Sdf.AttributeSpec(spec, f"primvars:{name}", Sdf.ValueTypeNames.Color3fArray)
    attr.default = Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(values, dtype=np.float32))
    attr.SetInfo("interpolation", interpolation)
    attr.documentation = doc


def _token_attr(spec, name, value):
    attr = Sdf.AttributeSpec(spec, name, Sdf.ValueTypeNames.Token, Sdf.VariabilityUniform)
    attr.default = value


def _write_refined_meshes(layer, result, display_scale):
    p = _refined_elements(result)
    _scope(layer, REFINED_ROOT)
    display = np.clip(p.vertex_values * display_scale, 0.0, 1.0)
    for mesh in result.scene.meshes:
        if mesh.output == "light":
            continue
        sel = np.flatnonzero((p.face >= mesh.first_face) & (p.face < mesh.first_face + mesh.face_count))
        if sel.size == 0:
            continue
        used, local = np.unique(p.corners[sel], return_inverse=True)
        spec = Sdf.CreatePrimInLayer(layer, f"{REFINED_ROOT}/{_prim_name(mesh.prim_path)}")
        spec.specifier = Sdf.SpecifierDef
        spec.typeName = "Mesh"
        _array_attr(
            spec,
            "points",
            Sdf.ValueTypeNames.Point3fArray,
            Vt.Vec3fArray.FromNumpy(p.vertices[used].astype(np.float32)),
        )
        _array_attr(
            spec, "faceVertexCounts", Sdf.ValueTypeNames.IntArray, Vt.IntArray.FromNumpy(np.full(sel.size, 3, np.int32))
        )
        _array_attr(
            spec,
            "faceVertexIndices",
            Sdf.ValueTypeNames.IntArray,
            Vt.IntArray.FromNumpy(local.astype(np.int32).reshape(-1)),
        )
        _token_attr(spec, "subdivisionScheme", "none")
        _color_primvar(spec, "radiosity", p.radiosity[sel], "uniform", RADIOSITY_DOC.replace("per face", "per patch"))
        if p.noise is not None:
            _color_primvar(spec, "radiosityNoise", p.noise[sel], "uniform", NOISE_DOC.replace("per face", "per patch"))
        _color_primvar(spec, "displayColor", display[used], "vertex", DISPLAY_DOC.format(scale=display_scale))
        _carry_corner_attributes(spec, result, p, sel)
        spec.SetInfo("customData", {"warprad_source_prim": mesh.prim_path})


def _refined_elements(result):
    """The triangles --refined-mesh writes: the patches, clusters as their members (clusters.refined_elements)."""
    p = result.patches
    if p.clusters is not None:
        from .clusters import refined_elements

        return refined_elements(result)
    return SimpleNamespace(
        vertices=p.vertices,
        corners=p.corners,
        face=p.face,
        radiosity=result.patch_radiosity,
        noise=result.patch_noise,
        vertex_values=result.vertex_radiosity,
        triangle=p.triangle,
        bary=p.bary,
    )


def _carry_corner_attributes(spec, result, elements, sel):
    """UVs and authored normals of the source, interpolated to the patch corners (faceVarying)."""
    scene = result.scene
    for values, name, type_name in (
        (scene.triangle_uv, "primvars:st", Sdf.ValueTypeNames.TexCoord2fArray),
        (scene.triangle_normal, "normals", Sdf.ValueTypeNames.Normal3fArray),
    ):
        if values is None:
            continue
        corners = corner_attribute(elements, values)[sel]
        if not np.all(np.isfinite(corners)):
            continue
        if name == "normals":
            corners /= np.linalg.norm(corners, axis=2, keepdims=True)
        attr = Sdf.AttributeSpec(spec, name, type_name)
        flat = np.ascontiguousarray(corners.reshape(-1, corners.shape[2]), dtype=np.float32)
        attr.default = (Vt.Vec2fArray if corners.shape[2] == 2 else Vt.Vec3fArray).FromNumpy(flat)
        attr.SetInfo("interpolation", "faceVarying")


def _array_attr(spec, name, type_name, value):
    attr = Sdf.AttributeSpec(spec, name, type_name)
    attr.default = value


def _prim_name(prim_path: str) -> str:
    return re.sub(r"[^A-Za-z0-9_]", "_", prim_path.strip("/")) or "root"


def _metadata(result, output_timings_s=None) -> dict:
    return {
        "version": __version__,
        "source": Path(result.scene.source_path).name,
        "settings": result.settings.as_dict(),
        "summary": _plain(result.summary),
        "timings_s": _plain({**result.timings_s, **(output_timings_s or {})}),
        "display_scale": float(result.display_scale),
        "radiosity_units": "outgoing radiance, units of emissiveColor",
        "working_color_space": WORKING_COLOR_SPACE,
    }


def _plain(value):
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value)
    return str(value)
