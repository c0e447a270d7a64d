"""MaterialX surfaces: shaders inlined in USD and materials of ``.mtlx`` documents USD could not compose.

usd-core ships no usdMtlx file-format plugin, so a reference, payload or
sublayer to a ``.mtlx`` asset composes nothing; a binding to a material it
would have brought resolves here instead: the arc is found on the bound
path's ancestors (or in a layer's sublayers), its document is read with
MaterialX, and the material is looked up by name (usdMtlx puts a document's
material ``M`` at ``/MaterialX/Materials/M``). Inlined shaders are USD
``Shader`` prims whose ``info:id`` is a MaterialX node definition, wired
through ``outputs:mtlx:surface``. Defaults come from MaterialX's standard
library (the nodedef), never from this module.

Radiosity reads two numbers per surface, both scene-linear Rec.709 RGB:

- diffuse albedo ``rho``:
  ``standard_surface``: lerp(base x base_color, subsurface_color, subsurface);
  ``open_pbr_surface``: lerp(base_weight x base_color, subsurface_color, subsurface_weight);
  ``gltf_pbr``: base_color; ``UsdPreviewSurface``: diffuseColor.
  Subsurface scattering is read as the diffuse lobe it replaces; metalness,
  specular, coat, sheen and transmission are ignored (radiosity is Lambertian).
- emitted radiance ``E``:
  ``standard_surface``: emission x emission_color (the renderer's scene-linear
  radiance, the units of UsdPreviewSurface ``emissiveColor``);
  ``open_pbr_surface``: emission_luminance x emission_color, where
  emission_luminance is in nits (cd/m^2). warprad's radiance unit is the one
  UsdLux light ``intensity`` is authored in, which UsdLux defines as nits, so
  the conversion is 1 nit -> 1 warprad radiance unit (no factor);
  ``gltf_pbr``: emissive x emissive_strength; ``UsdPreviewSurface``: emissiveColor.

Each colour or weight input is a value, or comes from an ``image`` or
``tiledimage`` node (directly or through a nodegraph) or a ``geompropvalue``
node (a primvar, averaged per face). Images are read once per (file,
colour space) by :func:`warprad.images.read_texture_image` into linear
Rec.709 and averaged per patch as UsdUVTexture is (:mod:`warprad.usd_textures`).
The file's colour space is the ``colorSpace`` metadata of the USD file input,
or in a document the input's active colorspace (its own, else its ancestors',
else the document's); when none is authored it is ``auto`` (the file's own
tag, else sRGB for 8-bit RGB(A), else linear as stored), as Hydra reads
untagged textures; their UV set is the ``geompropvalue`` on
``texcoord``, else ``st`` (MaterialX's ``UV0``, as usdMtlx maps it);
``tiledimage`` maps uv to (uv x uvtiling - uvoffset) x realworldtilesize /
realworldimagesize. Address modes: periodic -> repeat, clamp, mirror, and
constant -> black (the node's ``default`` is not honoured outside [0, 1]).
An image whose file is missing or cannot be decoded gives the node's
``default`` where one is authored (MaterialX's rule), else the input's own
value (the nodedef's default of 0 would turn a surface black over a missing
file); either way with one warning per material.
A colour made of two textures, a textured weight, or any other upstream
node cannot be read: the input falls back to its own value (authored, else
the nodedef's default), with one warning per material.
"""

from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import MaterialX as mx
import numpy as np
from pxr import Sdf, Usd, UsdShade

from .images import DEFAULT_MAX_MEGAPIXELS, read_texture_image
from .usd_textures import Texture

# Per surface model (MaterialX node category): the inputs read for rho and E.
# (weight, colour) of the base; (weight, colour) of subsurface or None; (weight, colour) of emission.
SURFACE_MODELS = {
    "standard_surface": (("base", "base_color"), ("subsurface", "subsurface_color"), ("emission", "emission_color")),
    "open_pbr_surface": (
        ("base_weight", "base_color"),
        ("subsurface_weight", "subsurface_color"),
        ("emission_luminance", "emission_color"),
    ),
    "gltf_pbr": ((None, "base_color"), None, ("emissive_strength", "emissive")),
    "UsdPreviewSurface": ((None, "diffuseColor"), None, (None, "emissiveColor")),
}
IMAGE_NODES = ("image", "tiledimage")
ADDRESS_MODES = {"periodic": "repeat", "clamp": "clamp", "mirror": "mirror", "constant": "black"}
DEFAULT_UV_PRIMVAR = "st"
# usdMtlx's translation of a document: materials live under this prim.
MTLX_MATERIALS_SCOPE = Sdf.Path("/MaterialX/Materials")
MTLX_DEFAULT_PRIM = Sdf.Path("/MaterialX")


@lru_cache(maxsize=1)
def standard_library() -> mx.Document:
    """MaterialX's data libraries (nodedefs and their defaults), loaded once."""
    library = mx.createDocument()
    mx.loadLibraries(mx.getDefaultDataLibraryFolders(), mx.getDefaultDataSearchPath(), library)
    return library


class Unreadable(Exception):
    """An input or material this module cannot evaluate; the message says why."""


@dataclass
class SurfaceRead:
    """What a MaterialX surface gives radiosity on a set of faces.

    ``rho``/``emission`` are (3,) or (F, 3) linear Rec.709 values (per face when
    a primvar drives them); a texture, when present, replaces the value on the
    patches it covers (the value is then the texture's mean, as a fallback).
    """

    rho: np.ndarray
    emission: np.ndarray
    rho_texture: Texture | None = None
    emission_texture: Texture | None = None


@dataclass
class MaterialReader:
    """Per-stage state: documents and images read once, materials warned about once."""

    warnings: list
    time_code: Usd.TimeCode = field(default_factory=Usd.TimeCode.Default)
    documents: dict = field(default_factory=dict)  # .mtlx path -> mx.Document | None
    images: dict = field(default_factory=dict)  # (path, colour space) -> ((H, W, 4) pixels or None, problems)
    warned: set = field(default_factory=set)
    surfaces: dict = field(default_factory=dict)  # material key -> SurfaceRead free of per-mesh primvars
    stage: Usd.Stage | None = None  # where bindings to uncomposed .mtlx materials are resolved
    max_megapixels: float = DEFAULT_MAX_MEGAPIXELS  # images above it are not read (warprad.images)
    # UsdPreviewSurface input path -> (its UsdUVTexture or None, the texture's mean), read once per stage.
    preview_textures: dict = field(default_factory=dict)
    clipped_textures: dict = field(default_factory=dict)  # id(texture) -> usd_in._clamp_reflectance_textures'

    def warn(self, material_key, message):
        if material_key not in self.warned:
            self.warned.add(material_key)
            self.warnings.append(message)

    def usd_surface(self, material: UsdShade.Material, shader: UsdShade.Shader, primvar_per_face):
        """The SurfaceRead of an inlined MaterialX (or ND_UsdPreviewSurface) shader; None if not one."""
        key = str(material.GetPath())
        if key in self.surfaces:
            return self.surfaces[key]
        node = _UsdNode.wrap(shader, self.time_code)
        if node is None or node.category not in SURFACE_MODELS:
            return None
        return self._surface(node, key, primvar_per_face)

    def document_surface(self, stage: Usd.Stage, target: Sdf.Path, primvar_per_face):
        """The SurfaceRead of the .mtlx material a binding to ``target`` names; None without such an arc."""
        key = str(target)
        if key in self.surfaces:
            return self.surfaces[key]
        found = _uncomposed_mtlx_arcs(stage, target)
        if not found:
            return None
        for document_path, mtlx_path in found:
            document = self._document(document_path, key)
            material = _material_in(document, mtlx_path) if document is not None else None
            if material is None:
                continue
            shader_input = material.getInput("surfaceshader")
            shader = shader_input.getConnectedNode() if shader_input is not None else None
            node = _MxNode(shader, document_path) if shader is not None else None
            if node is None or node.category not in SURFACE_MODELS:
                model = shader.getCategory() if shader is not None else "nothing"
                self.warn(
                    key,
                    f"{target}: MaterialX material '{material.getName()}' in {document_path} has a "
                    f"'{model}' surface, which is not read; using displayColor or default",
                )
                self.surfaces[key] = SurfaceRead(None, None)
                return self.surfaces[key]
            return self._surface(node, key, primvar_per_face)
        names = ", ".join(sorted({str(p) for p, _ in found}))
        self.warn(
            key,
            f"{target}: bound material is in no MaterialX document its arcs name ({names}); "
            "using displayColor or default",
        )
        self.surfaces[key] = SurfaceRead(None, None)
        return self.surfaces[key]

    def _document(self, path, key):
        if path not in self.documents:
            document = None
            if not Path(path).is_file():
                self.warn(key, f"{key}: MaterialX document {path} not found; using displayColor or default")
            else:
                document = mx.createDocument()
                try:
                    mx.readFromXmlFile(document, path)
                except mx.Exception as exc:
                    self.warn(
                        key, f"{key}: cannot read MaterialX document {path}: {exc}; using displayColor or default"
                    )
                    document = None
                else:
                    document.setDataLibrary(standard_library())
            self.documents[path] = document
        return self.documents[path]

    def _surface(self, node, key, primvar_per_face) -> SurfaceRead:
        (base_w, base_c), subsurface, (emit_w, emit_c) = SURFACE_MODELS[node.category]
        context = _Evaluation(self, node, key, primvar_per_face)
        rho = context.product(base_w, base_c)
        if subsurface is not None:
            weight = context.weight(subsurface[0])
            if weight.texture is not None or np.any(weight.value != 0):
                rho = context.combine(lambda: rho.lerp(context.colour(subsurface[1]), weight), rho)
        emission = context.product(emit_w, emit_c)
        rho_texture, rho_value = rho.finish(context)
        emission_texture, emission_value = emission.finish(context)
        surface = SurfaceRead(rho_value, emission_value, rho_texture, emission_texture)
        if not context.read_primvars:  # the same on every mesh bound to it: evaluated (and its pixels baked) once
            self.surfaces[key] = surface
        return surface

    def image(self, path, colour_space):
        """(H, W, 3 or 4) float32 pixels in the working space, read once per (file, colour space); or the reason not."""
        if (path, colour_space) not in self.images:
            problems = []
            pixels = read_texture_image(path, colour_space, problems, self.max_megapixels)
            if pixels is not None and pixels.shape[2] == 3:  # Texture lookups read four channels
                pixels = np.concatenate([pixels, np.ones(pixels.shape[:2] + (1,), dtype=pixels.dtype)], axis=2)
            self.images[(path, colour_space)] = (pixels, "; ".join(problems))
        return self.images[(path, colour_space)]


@dataclass
class _Affine:
    """value + scale x texture (texture optional): what products and sums of inputs stay within."""

    value: np.ndarray  # (3,) or (F, 3)
    texture: Texture | None = None
    scale: np.ndarray = field(default_factory=lambda: np.ones(3))

    def times(self, weight: "_Affine") -> "_Affine":
        if weight.texture is not None and self.texture is not None:
            raise Unreadable("a texture times a texture")
        if weight.texture is not None:
            return _Affine(weight.value * self.value, weight.texture, weight.scale * self.value)
        return _Affine(self.value * weight.value, self.texture, self.scale * weight.value)

    def lerp(self, other: "_Affine", weight: "_Affine") -> "_Affine":
        if weight.texture is not None or (self.texture is not None and other.texture is not None):
            raise Unreadable("a blend of two textures or a textured weight")
        w = weight.value
        texture = self.texture if self.texture is not None else other.texture
        scale = self.scale * (1 - w) if self.texture is not None else other.scale * w
        return _Affine(self.value * (1 - w) + other.value * w, texture, scale)

    def finish(self, context):
        """(Texture with value and scale baked into its pixels, or None; the value per face or (3,))."""
        if self.texture is None:
            return None, np.asarray(self.value, dtype=np.float64)
        value = np.asarray(self.value, dtype=np.float64)
        if value.ndim > 1 or np.asarray(self.scale).ndim > 1:
            context.fail("a texture combined with a per-face primvar")
            return None, np.broadcast_to(value, (3,)) if value.ndim == 1 else value
        t = self.texture
        rgb = t.image[..., t.channels]
        if np.all(self.scale == 1) and np.all(value == 0):
            return t, np.clip(rgb.reshape(-1, 3).mean(axis=0, dtype=np.float64), 0.0, None)
        pixels = np.ones(t.image.shape[:2] + (4,), dtype=np.float32)
        pixels[..., :3] = rgb * self.scale.astype(np.float32) + value.astype(np.float32)
        baked = Texture(pixels, [0, 1, 2], t.wrap, t.uv_primvar, t.path, t.uv_scale, t.uv_offset, t.color_space)
        return baked, np.clip(pixels[..., :3].reshape(-1, 3).mean(axis=0, dtype=np.float64), 0.0, None)


class _Evaluation:
    """Evaluates one surface node's inputs, falling back (and warning once) on what it cannot read."""

    def __init__(self, reader, node, key, primvar_per_face):
        self.reader, self.node, self.key, self.primvar_per_face = reader, node, key, primvar_per_face
        self.read_primvars = False  # True once an input came from a mesh's primvar

    def fail(self, reason):
        self.reader.warn(self.key, f"{self.key}: MaterialX {self.node.category}: {reason}; using the input's own value")

    def product(self, weight_name, colour_name) -> _Affine:
        colour = self.colour(colour_name)
        if weight_name is None:
            return colour
        weight = self.weight(weight_name)
        return self.combine(lambda: colour.times(weight), _Affine(colour.value * weight.value))

    def combine(self, combination, fallback) -> _Affine:
        try:
            return combination()
        except Unreadable as exc:
            self.fail(str(exc))
            return fallback

    def weight(self, name) -> _Affine:
        term = self._input(self.node, name)
        if term.texture is not None:
            term.texture.channels = [term.texture.channels[0]] * 3
        return term

    def colour(self, name) -> _Affine:
        return self._input(self.node, name)

    def _input(self, node, name) -> _Affine:
        try:
            return self._connected(node, name) or _Affine(_as_rgb(node.value(name)))
        except Unreadable as exc:
            self.fail(f"input '{name}': {exc}")
            return _Affine(_as_rgb(node.value(name)))

    def _connected(self, node, name):
        source = node.source(name)
        if source is None:
            return None
        upstream, output = source
        if upstream is None:
            raise Unreadable(f"its source {output} is not a MaterialX node")
        if upstream.category in IMAGE_NODES:
            if not upstream.file("file")[0]:  # no file: MaterialX gives the node's default
                return _Affine(_as_rgb(upstream.value("default")))
            try:
                return _Affine(np.zeros(3), self._texture(upstream, output))
            except Unreadable as exc:
                # An image that cannot be read gives its authored default (MaterialX's rule); without
                # one, the input's own value (see the module docstring).
                if not upstream.authored("default"):
                    raise
                default = _as_rgb(upstream.value("default"))
                self.reader.warn(self.key, f"{self.key}: MaterialX {exc}; using the image's default {tuple(default)}")
                return _Affine(default)
        if upstream.category == "extract":  # one channel of a colour or vector
            inner = self._connected(upstream, "in") or _Affine(_as_rgb(upstream.value("in")))
            channel = int(upstream.value("index") or 0)
            if inner.texture is not None:
                inner.texture.channels = [inner.texture.channels[channel]] * 3
                inner.scale = np.full(3, np.broadcast_to(inner.scale, (3,))[channel])
            return _Affine(
                np.repeat(np.asarray(inner.value)[..., channel : channel + 1], 3, axis=-1), inner.texture, inner.scale
            )
        if upstream.category == "geompropvalue":
            primvar = str(upstream.value("geomprop") or "")
            self.read_primvars = True
            values = self.primvar_per_face(primvar) if primvar else None
            if values is None:
                return _Affine(_as_rgb(upstream.value("default")))
            return _Affine(_as_rgb_rows(values))
        if upstream.category in ("dot", "convert"):  # pass-through nodes
            return self._connected(upstream, "in") or _Affine(_as_rgb(upstream.value("in")))
        raise Unreadable(f"node '{upstream.path}' ({upstream.category}) is not read")

    def _texture(self, image, output) -> Texture:
        file_path, colour_space = image.file("file")
        if not file_path:
            raise Unreadable(f"{image.path}: no image file")
        if not Path(file_path).is_file():
            raise Unreadable(f"{image.path}: image file {file_path} not found")
        pixels, problem = self.reader.image(file_path, colour_space or "auto")
        if pixels is None:
            raise Unreadable(f"{image.path}: {problem}")
        if problem:
            self.reader.warn((file_path, "read"), problem)
        uv_primvar = DEFAULT_UV_PRIMVAR
        coordinates = image.source("texcoord")
        if coordinates is not None:
            upstream = coordinates[0]
            if upstream is not None and upstream.category == "geompropvalue":
                uv_primvar = str(upstream.value("geomprop") or DEFAULT_UV_PRIMVAR)
            elif upstream is None or upstream.category != "texcoord":
                raise Unreadable(f"{image.path}: texcoord from a node other than texcoord or geompropvalue")
            elif int(upstream.value("index") or 0) != 0:
                raise Unreadable(f"{image.path}: texcoord index {upstream.value('index')} (only UV0 = 'st' is read)")
        scale, offset = np.ones(2), np.zeros(2)
        if image.category == "tiledimage":
            size_ratio = np.asarray(image.value("realworldtilesize"), float) / np.asarray(
                image.value("realworldimagesize"), float
            )
            scale = np.asarray(image.value("uvtiling"), float) * size_ratio
            offset = -np.asarray(image.value("uvoffset"), float) * size_ratio
            wrap = ("repeat", "repeat")
        else:
            wrap = tuple(
                ADDRESS_MODES.get(str(image.value(a) or "periodic"), "repeat") for a in ("uaddressmode", "vaddressmode")
            )
        channels = [0, 1, 2] if image.output_type in ("color3", "color4", "vector3", "vector4") else [0, 0, 0]
        return Texture(pixels, channels, wrap, uv_primvar, file_path, scale, offset, colour_space or "")


def _as_rgb(value) -> np.ndarray:
    """A MaterialX or USD value as (3,) float64: a float is grey, a 4-vector drops its alpha."""
    if value is None:
        return np.zeros(3)
    array = np.atleast_1d(np.asarray(list(value) if not np.isscalar(value) else value, dtype=np.float64))
    if array.size == 1:
        return np.repeat(array, 3)
    return np.pad(array, (0, max(0, 3 - array.size)))[:3]


def _as_rgb_rows(values) -> np.ndarray:
    values = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    if values.shape[1] == 1:
        return np.repeat(values, 3, axis=1)
    return np.pad(values, ((0, 0), (0, max(0, 3 - values.shape[1]))))[:, :3]


class _UsdNode:
    """A UsdShade Shader whose info:id is a MaterialX nodedef, read through the nodedef's defaults."""

    def __init__(self, shader, nodedef, time_code):
        self.shader, self.nodedef, self.time_code = shader, nodedef, time_code
        self.path = str(shader.GetPath())
        self.category = nodedef.getNodeString()
        self.output_type = nodedef.getType()

    @classmethod
    def wrap(cls, shader, time_code):
        shader_id = shader.GetIdAttr().Get() if shader else None
        nodedef = standard_library().getNodeDef(str(shader_id)) if shader_id else None
        return cls(shader, nodedef, time_code) if nodedef is not None else None

    def _attribute(self, name):
        """(the attribute holding the input's value or None, the upstream output or None)."""
        shader_input = self.shader.GetInput(name)
        if not shader_input:
            return None, None
        for attr in shader_input.GetValueProducingAttributes():
            if UsdShade.Utils.GetType(attr.GetName()) == UsdShade.AttributeType.Output:
                own = shader_input.GetAttr()
                return (own if own.HasAuthoredValue() else None), attr
            if attr.HasValue():
                return attr, None
        return None, None

    def value(self, name):
        attr, _ = self._attribute(name)
        if attr is not None:
            value = attr.Get(self.time_code)
            return value.resolvedPath if isinstance(value, Sdf.AssetPath) else value
        default = self.nodedef.getActiveInput(name)
        return default.getValue() if default is not None else None

    def authored(self, name) -> bool:
        return self._attribute(name)[0] is not None

    def source(self, name):
        _, output = self._attribute(name)
        if output is None:
            return None
        node = _UsdNode.wrap(UsdShade.Shader(output.GetPrim()), self.time_code)
        return node, str(output.GetPath()) if node is None else UsdShade.Utils.GetBaseNameAndType(output.GetName())[0]

    def file(self, name):
        attr, _ = self._attribute(name)
        if attr is None:
            return None, ""
        asset = attr.Get(self.time_code)
        path = asset.resolvedPath if isinstance(asset, Sdf.AssetPath) else None
        if not path and isinstance(asset, Sdf.AssetPath) and asset.path:
            path = str(Path(asset.path))  # unresolved: reported as not found by its authored name
        return path, str(attr.GetColorSpace() or "")


class _MxNode:
    """A node of a MaterialX document, values through nodegraph interfaces and nodedef defaults."""

    def __init__(self, node, document_path):
        self.node, self.document_path = node, document_path
        self.path = f"{document_path}:{node.getNamePath()}"
        self.category = node.getCategory()
        self.output_type = node.getType()

    def _input(self, name):
        """The input that holds the value or the connection: through nodegraph interface inputs."""
        port = self.node.getInput(name)
        while port is not None and port.getInterfaceName():
            port = port.getInterfaceInput()
        return port

    def value(self, name):
        port = self._input(name)
        if port is not None and port.getValueString():
            return port.getValue()
        nodedef = self.node.getNodeDef()
        default = nodedef.getActiveInput(name) if nodedef is not None else None
        return default.getValue() if default is not None else None

    def authored(self, name) -> bool:
        port = self._input(name)
        return port is not None and bool(port.getValueString())

    def source(self, name):
        port = self._input(name)
        if port is None or not (port.getNodeName() or port.getNodeGraphString() or port.getOutputString()):
            return None
        upstream = port.getConnectedNode()
        if upstream is None:
            return None, f"{self.path}.{name}"
        return _MxNode(upstream, self.document_path), port.getOutputString() or "out"

    def file(self, name):
        port = self._input(name)
        if port is None or not port.getValueString():
            return None, ""
        relative = port.getResolvedValueString()
        path = Path(relative) if Path(relative).is_absolute() else Path(self.document_path).parent / relative
        return str(path), str(port.getActiveColorSpace() or "")


def _uncomposed_mtlx_arcs(stage, target: Sdf.Path) -> list:
    """(.mtlx path, path inside usdMtlx's translation) for each arc that would have brought ``target``.

    Looks at the references and payloads in the prim specs of ``target`` and its
    ancestors (variants included), then at the sublayers of the stage's layers.
    """
    found = []
    path = target
    while path != Sdf.Path.absoluteRootPath:
        prim = stage.GetPrimAtPath(path)
        for spec in prim.GetPrimStack() if prim else ():
            for arc in _items(spec.referenceList) + _items(spec.payloadList):
                if arc.assetPath.lower().endswith(".mtlx"):
                    root = arc.primPath if not arc.primPath.isEmpty else MTLX_DEFAULT_PRIM
                    inside = root.AppendPath(target.MakeRelativePath(path)) if target != path else root
                    found.append((spec.layer.ComputeAbsolutePath(arc.assetPath), inside))
        path = path.GetParentPath()
    for layer in stage.GetLayerStack():
        for sublayer in layer.subLayerPaths:
            if sublayer.lower().endswith(".mtlx"):
                found.append((layer.ComputeAbsolutePath(sublayer), target))
    return found


def _items(list_op) -> list:
    return (
        list(list_op.explicitItems)
        + list(list_op.prependedItems)
        + list(list_op.appendedItems)
        + list(list_op.addedItems)
    )


def _material_in(document, mtlx_path: Sdf.Path):
    """The surfacematerial node usdMtlx would have put at ``mtlx_path`` (by name, under /MaterialX/Materials)."""
    if mtlx_path.HasPrefix(MTLX_MATERIALS_SCOPE) and mtlx_path != MTLX_MATERIALS_SCOPE:
        name = str(mtlx_path.MakeRelativePath(MTLX_MATERIALS_SCOPE)).split("/")[0]
    else:
        name = mtlx_path.name
    node = document.getNode(name) if name else None
    return node if node is not None and node.getType() == "material" else None
