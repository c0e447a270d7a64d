"""Texture images read through OpenImageIO, into one linear working colour space.

``read_texture_image`` reads any format the ``openimageio`` wheel reads (EXR,
HDR, TIFF, TX, PNG, JPEG, ...) and returns float32 pixels:

- sample formats are normalised: 8- and 16-bit (and other) integers to [0, 1],
  half and float as stored (EXR and HDR hold linear values);
- colour is converted into :data:`WORKING_COLOR_SPACE`, ``lin_rec709``: linear
  values on the Rec.709 / sRGB primaries, D65 white. Every radiance and
  reflectance in a bake is in it (the output layer records the name in its
  ``customLayerData``). Conversions are OpenImageIO's own (``colorconvert``,
  with the OpenColorIO config it ships, or the one ``$OCIO`` names): the sRGB
  transfer curve, and ACEScg (AP1 primaries, D60) by the ACES AP1 -> Rec.709
  matrix with its Bradford white adaptation;
- an image over ``max_megapixels`` is refused from its header, before any pixel
  is decoded, unless the file holds a MIP level within the budget: then the
  largest such level is read (a 196-Mpx PNG of 220 KB is a few KB of header
  and zlib stream that would decode to gigabytes).

Colour-space names: UsdUVTexture's ``sourceColorSpace`` tokens (``auto``,
``sRGB``, ``raw``) and any name the colour config resolves, which includes the
MaterialX ones (``srgb_texture``, ``lin_rec709``, ``acescg``, ``g22_rec709``,
``lin_adobergb``, ``raw``, ...). ``auto`` follows the UsdPreviewSurface spec:
the file's own colour-space metadata when it names one, else sRGB for 8-bit
images of 3 or 4 channels, else the values as stored (linear). ``raw`` keeps
values as stored (data: no conversion).

A missing, unreadable, corrupt, over-budget or unsupported image is not an
error of the bake: the reader appends one warning naming the file and the
reason and returns None, and the caller uses the shader input's fallback.
"""

import os
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

WORKING_COLOR_SPACE = "lin_rec709"
DEFAULT_MAX_MEGAPIXELS = 64.0
# The UsdUVTexture sourceColorSpace token for sRGB, as the colour config names it.
USD_COLOR_SPACE_NAMES = {"sRGB": "srgb_texture"}
RAW_NAMES = ("raw", "Raw", "data", "")
MAX_CHANNELS = 4  # colour and alpha; further channels (depth, AOVs) are not texture colour

_color_config = None


def color_config() -> "oiio.ColorConfig":
    """OpenImageIO's colour config (built once: parsing it costs milliseconds)."""
    global _color_config
    if _color_config is None:
        _color_config = oiio.ColorConfig()
    return _color_config


def read_texture_image(path, color_space="auto", warnings=None, max_megapixels=DEFAULT_MAX_MEGAPIXELS):
    """(H, W, C) float32 pixels of ``path`` in :data:`WORKING_COLOR_SPACE`, or None.

    Row 0 is the image's top row. C is 3 (RGB) or 4 (RGBA): grey images are
    expanded to R = G = B. ``color_space`` names the file's encoding (see the
    module docstring). Alpha is returned unassociated (as stored in PNG/TIFF)
    and is never colour converted. Non-finite pixels become 0 with a warning.
    On failure one warning naming the file and the reason goes to ``warnings``
    (a list) and None is returned.
    """
    warnings = [] if warnings is None else warnings
    try:
        pixels, notes = _read(Path(path), str(color_space or "auto"), float(max_megapixels))
    except _ImageProblem as problem:
        warnings.append(f"texture {path}: {problem}; using the input's fallback value")
        return None
    warnings.extend(f"texture {path}: {note}" for note in notes)
    return pixels


class _ImageProblem(Exception):
    pass


def _first_line(text: str) -> str:
    lines = [line.strip() for line in str(text).splitlines() if line.strip()]
    return lines[0][:200] if lines else "unknown error"


def _read(path: Path, color_space: str, max_megapixels: float):
    if not path.is_file():
        raise _ImageProblem("no such file" if not path.exists() else "not a file")
    oiio.geterror()  # drop any message an earlier failure left behind
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)  # texture alpha is a separate channel, not premultiplied
    notes = []
    level, spec, source_space = _inspect_header(path, config, color_space, max_megapixels, notes)
    channels = min(spec.nchannels, MAX_CHANNELS)
    image = oiio.ImageBuf(str(path), 0, level, config)
    with _decoder_messages_silenced():
        read = image.read(0, level, 0, channels, True, oiio.FLOAT)
    if not read or image.has_error:
        message = _first_line(image.geterror())
        oiio.geterror()  # the decoder's copy of the message, which OpenImageIO would print at exit
        raise _ImageProblem(f"cannot decode: {message}")
    if channels < 3:  # grey (and alpha) to R = G = B (and alpha)
        image = oiio.ImageBufAlgo.channels(image, (0, 0, 0) if channels == 1 else (0, 0, 0, 1))
    _to_working_space(image, source_space)
    pixels = np.asarray(image.get_pixels(oiio.FLOAT), dtype=np.float32).reshape(spec.height, spec.width, -1)
    if not np.all(np.isfinite(pixels)):
        bad = int(np.count_nonzero(~np.isfinite(pixels)))
        notes.append(f"{bad} non-finite sample(s) (NaN or Inf) read as 0")
        pixels = np.where(np.isfinite(pixels), pixels, np.float32(0.0))
    return pixels, notes


def _inspect_header(path: Path, config, color_space: str, max_megapixels: float, notes):
    """(MIP level to read, its spec, the colour config's name for the file's encoding) from the header alone."""
    with _decoder_messages_silenced():
        image = oiio.ImageInput.open(str(path), config)
    if image is None:
        raise _ImageProblem(f"cannot read: {_first_line(oiio.geterror())}")
    try:
        level, spec = _level_within_budget(image, max_megapixels, notes)
        if spec.deep or spec.depth > 1:
            raise _ImageProblem("deep and volume images are not supported as textures")
        return level, spec, _source_space(color_space, spec, min(spec.nchannels, MAX_CHANNELS))
    finally:
        image.close()


@contextmanager
def _decoder_messages_silenced():
    """File descriptor 2 closed to libpng, which prints its own copy of an error that OpenImageIO then
    returns (and the warning reports): one message per bad file, not two."""
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _level_within_budget(image, max_megapixels: float, notes):
    """(MIP level, its spec): the full image if it fits the budget, else the largest MIP level that does."""
    full = image.spec()
    budget = max_megapixels * 1e6
    if full.width * full.height <= budget:
        return 0, full
    level = 1
    while image.seek_subimage(0, level):
        spec = image.spec()
        if spec.width * spec.height <= budget:
            notes.append(
                f"{full.width} x {full.height} exceeds the {max_megapixels:g}-megapixel texture budget; "
                f"read its MIP level {level} ({spec.width} x {spec.height}) instead"
            )
            return level, spec
        level += 1
    raise _ImageProblem(
        f"{full.width} x {full.height} ({full.width * full.height / 1e6:.3g} megapixels) exceeds the "
        f"{max_megapixels:g}-megapixel texture budget (raise it with --max-texture-megapixels)"
    )


def _source_space(color_space: str, spec, channels: int) -> str:
    """The colour config's name for the file's encoding ("" for data: no conversion)."""
    if color_space != "auto":
        return USD_COLOR_SPACE_NAMES.get(color_space, color_space)
    tagged = spec.get_string_attribute("oiio:ColorSpace")
    if tagged and color_config().getColorSpaceIndex(color_config().resolve(tagged)) >= 0:
        return tagged
    if spec.format.basetype == oiio.UINT8 and channels in (3, 4):
        return "srgb_texture"
    return ""


def _to_working_space(image, source_space: str):
    """Convert the colour channels of ``image`` (an ImageBuf, 3 or 4 channels) in place; alpha is left as it is."""
    config = color_config()
    if source_space in RAW_NAMES:
        return
    resolved = config.resolve(source_space)
    if config.getColorSpaceIndex(resolved) < 0:
        raise _ImageProblem(f"unknown colour space '{source_space}'")
    if config.isData(resolved) or config.equivalent(resolved, WORKING_COLOR_SPACE):
        return
    if not oiio.ImageBufAlgo.colorconvert(image, image, resolved, WORKING_COLOR_SPACE, False):
        raise _ImageProblem(f"cannot convert from colour space '{source_space}': {_first_line(image.geterror())}")
