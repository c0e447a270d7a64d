"""UsdUVTexture inputs of UsdPreviewSurface, averaged over each patch through its UVs.

A ``diffuseColor`` or ``emissiveColor`` connected to a ``UsdUVTexture`` output
is read from its ``inputs:file`` by warprad.images (OpenImageIO) into the linear
working colour space, from the encoding ``sourceColorSpace`` names (``auto``,
``sRGB``, ``raw``; when it is ``auto`` and the file input carries USD
``colorSpace`` metadata, that name), then ``value * scale + bias``; ``wrapS``/``wrapT`` repeat, mirror, clamp or black;
the UVs come from the primvar named by the ``UsdPrimvarReader_float2`` on
``inputs:st`` (``st`` if none). USD's st (0, 0) is the image's bottom-left.
Each patch takes the mean of bilinear lookups at a few points spread over it.
"""

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pxr import Sdf, UsdShade

from .images import DEFAULT_MAX_MEGAPIXELS, read_texture_image

# Barycentric sample points per patch: the centroid and three inner points.
PATCH_SAMPLES = np.array([[1 / 3, 1 / 3, 1 / 3], [2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3]])
OUTPUT_CHANNELS = {"rgb": [0, 1, 2], "r": [0, 0, 0], "g": [1, 1, 1], "b": [2, 2, 2], "a": [3, 3, 3]}


@dataclass
class Texture:
    image: np.ndarray  # (H, W, 4) float32, linear (images.WORKING_COLOR_SPACE), scale and bias applied
    channels: list
    wrap: tuple  # (wrapS, wrapT)
    uv_primvar: str
    path: str
    # Lookups read the image at uv * uv_scale + uv_offset (MaterialX tiledimage; identity otherwise).
    uv_scale: np.ndarray = field(default_factory=lambda: np.ones(2))
    uv_offset: np.ndarray = field(default_factory=lambda: np.zeros(2))
    color_space: str = ""  # the colour space the file was decoded from, for reports


def connected_texture(shader_input, time_code, warnings, max_megapixels=DEFAULT_MAX_MEGAPIXELS) -> Texture | None:
    """The UsdUVTexture driving this input, or None when it is a plain value or its image cannot be read."""
    for attr in shader_input.GetValueProducingAttributes():
        if UsdShade.Utils.GetType(attr.GetName()) != UsdShade.AttributeType.Output:
            continue
        shader = UsdShade.Shader(attr.GetPrim())
        if shader.GetIdAttr().Get() != "UsdUVTexture":
            warnings.append(
                f"{shader.GetPath()}: shader '{shader.GetIdAttr().Get()}' is not read; using the input's value"
            )
            return None
        output_name = UsdShade.Utils.GetBaseNameAndType(attr.GetName())[0]
        return _read_texture(shader, output_name, time_code, warnings, max_megapixels)
    return None


def _value(shader, name, default, time_code):
    shader_input = shader.GetInput(name)
    if not shader_input:
        return default
    for attr in shader_input.GetValueProducingAttributes():
        if UsdShade.Utils.GetType(attr.GetName()) == UsdShade.AttributeType.Input and attr.HasValue():
            return attr.Get(time_code)
    return default


def _read_texture(shader, output_name, time_code, warnings, max_megapixels) -> Texture | None:
    asset = _value(shader, "file", None, time_code)
    path = asset.resolvedPath if isinstance(asset, Sdf.AssetPath) else None
    if not path or not Path(path).is_file():
        return _unread(shader, output_name, time_code, warnings, f"texture file {asset} not found")
    colour_space = str(_value(shader, "sourceColorSpace", "auto", time_code))
    file_attr = shader.GetInput("file").GetAttr()
    if colour_space == "auto" and file_attr.HasColorSpace():
        colour_space = str(file_attr.GetColorSpace())
    image_warnings = []
    pixels = read_texture_image(path, colour_space, image_warnings, max_megapixels)
    if pixels is None:
        return _unread(shader, output_name, time_code, warnings, "; ".join(image_warnings) or f"cannot read {path}")
    warnings.extend(f"{shader.GetPath()}: {w}" for w in image_warnings)
    if pixels.shape[2] == 3:
        pixels = np.concatenate([pixels, np.ones(pixels.shape[:2] + (1,), dtype=np.float32)], axis=2)
    scale = np.asarray(_value(shader, "scale", (1, 1, 1, 1), time_code), dtype=np.float32)
    bias = np.asarray(_value(shader, "bias", (0, 0, 0, 0), time_code), dtype=np.float32)
    wrap = (
        str(_value(shader, "wrapS", "useMetadata", time_code)),
        str(_value(shader, "wrapT", "useMetadata", time_code)),
    )
    return Texture(
        pixels * scale + bias, OUTPUT_CHANNELS.get(output_name, [0, 1, 2]), wrap, _uv_name(shader, time_code), path
    )


def _unread(shader, output_name, time_code, warnings, problem) -> Texture | None:
    """A texture that cannot be read: its authored ``inputs:fallback`` (UsdUVTexture's rule, without scale
    and bias) as a one-texel texture, or None (the surface input's own value) where none is authored: the
    schema's (0, 0, 0, 1) would turn a surface black over a missing file."""
    fallback = _value(shader, "fallback", None, time_code)  # a shader input has no schema fallback: authored
    if fallback is None:
        warnings.append(f"{shader.GetPath()}: {problem}; using the surface input's own value")
        return None
    texel = np.asarray(fallback, dtype=np.float32).reshape(1, 1, 4)
    channels = OUTPUT_CHANNELS.get(output_name, [0, 1, 2])
    warnings.append(f"{shader.GetPath()}: {problem}; using its inputs:fallback {tuple(texel[0, 0, channels].tolist())}")
    return Texture(texel, channels, ("clamp", "clamp"), _uv_name(shader, time_code), f"{shader.GetPath()}.fallback")


def _uv_name(shader, time_code) -> str:
    st = shader.GetInput("st")
    for attr in st.GetValueProducingAttributes() if st else []:
        reader = UsdShade.Shader(attr.GetPrim())
        if reader and str(reader.GetIdAttr().Get()).startswith("UsdPrimvarReader"):
            return str(_value(reader, "varname", "st", time_code))
    return "st"


def _wrap(coord, mode, size):
    if mode == "clamp":
        return np.clip(coord, 0, size - 1), np.ones(coord.shape, bool)
    if mode == "mirror":
        period = np.mod(coord, 2 * size)
        return np.where(period < size, period, 2 * size - 1 - period), np.ones(coord.shape, bool)
    if mode == "black":
        return np.clip(coord, 0, size - 1), (coord >= 0) & (coord < size)
    return np.mod(coord, size), np.ones(coord.shape, bool)  # repeat, also for useMetadata


def sample(texture: Texture, uv) -> np.ndarray:
    """Bilinear lookup at (N, 2) st coordinates -> (N, 3) linear values."""
    h, w = texture.image.shape[:2]
    uv = uv * np.asarray(texture.uv_scale) + np.asarray(texture.uv_offset)
    x = uv[:, 0] * w - 0.5
    y = (1.0 - uv[:, 1]) * h - 0.5
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    out = np.zeros((len(uv), 4))
    for dx, dy, weight in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        xi, xin = _wrap(x0 + dx, texture.wrap[0], w)
        yi, yin = _wrap(y0 + dy, texture.wrap[1], h)
        out += weight * texture.image[yi, xi] * (xin & yin)[:, None]
    return out[:, texture.channels]


def patch_means(texture: Texture, patch_uv) -> np.ndarray:
    """(n, 3) mean texture value over patches whose corners have UVs ``patch_uv`` (n, 3, 2)."""
    points = np.einsum("sc,ncd->nsd", PATCH_SAMPLES, patch_uv).reshape(-1, 2)
    return sample(texture, points).reshape(len(patch_uv), len(PATCH_SAMPLES), 3).mean(axis=1)


def connected_primvar(shader_input, primvar_per_face, time_code):
    """(F, 3) per-face values of the primvar a UsdPrimvarReader on this input names, else None.

    ``primvar_per_face(name)`` gives the mesh's (F, k) face means or None when the
    mesh lacks it; then the reader's ``fallback`` input holds ((3,) values). A
    float primvar is grey; a float2 is (x, y, 0), as a colour input receives it.
    """
    for attr in shader_input.GetValueProducingAttributes():
        if UsdShade.Utils.GetType(attr.GetName()) != UsdShade.AttributeType.Output:
            continue
        reader = UsdShade.Shader(attr.GetPrim())
        if not str(reader.GetIdAttr().Get()).startswith("UsdPrimvarReader_"):
            return None
        values = primvar_per_face(str(_value(reader, "varname", "", time_code)))
        if values is None:
            fallback = _value(reader, "fallback", None, time_code)
            return _rgb(np.atleast_2d(np.asarray(fallback if fallback is not None else 0.0, dtype=np.float64)))[0]
        return _rgb(values)
    return None


def _rgb(values) -> np.ndarray:
    if values.shape[1] == 1:
        return np.repeat(values, 3, axis=1)
    return np.pad(values, ((0, 0), (0, max(0, 3 - values.shape[1]))))[:, :3]
