"""Textured dome lights: a UsdLux DomeLight or DomeLight_1 with ``inputs:texture:file``.

Radiance from direction w is L(w) = intensity x 2^exposure x color (x the other
factors of usd_lights.light_radiance) x the texture at w, the texture read by
warprad.images into the linear working colour space (from the encoding the
file attribute's USD ``colorSpace`` metadata names, else ``auto``: sRGB for an
8-bit image, linear for EXR and HDR). An untextured dome is a
uniform L and keeps the form-factor rays' escaped fraction (warprad.sky).

Orientation (UsdLux): a ``latlong`` map follows the OpenEXR lat-long layout
in the dome's frame: x is longitude, +pi at the image's left edge and -pi at its
right, y is latitude, +pi/2 (the top pole, +Y) on the top row; longitude 0
is +Z and +pi/2 is +X. The dome's frame is its prim's world transform (its
rotation part: scale and shear of a light at infinity mean nothing), after,
for a DomeLight_1, the ``poleAxis`` alignment: ``Y`` keeps the pole on +Y, ``Z``
and ``scene`` on a Z-up stage turn it onto +Z by +90 degrees about X (+Y -> +Z,
+Z -> -Y), as UsdImaging does. A plain DomeLight's pole is +Y in its frame
whatever the stage's up axis. ``automatic`` is read as ``latlong``; the other
formats (angular, mirroredBall, cubeMapVerticalCross) are a warning and a
uniform dome.

Incident radiance per patch (irradiance / pi, radiance units):

    H_i = 1/pi int_hemisphere L(w) cos(theta) V(w) dw

estimated by a pass of its own, two strategies combined by the balance
heuristic (Veach 1997): n_c cosine rays (pdf cos/pi) and n_m rays drawn from
the map (a pixel with probability proportional to its summed RGB x
sin(theta), then uniform within it: pdf p_pixel W H / (2 pi^2 sin theta) per
steradian). Each sample, whichever strategy drew it, contributes
L cos V / (n_c cos + pi n_m pdf_map) and H_i is their sum; the visibility V is an
any-hit shadow ray against the bake's BVH. The map strategy keeps the noise of
small bright areas (a sun in an HDRI) low, the cosine strategy that of broad ones
near the horizon.

The radiance L a ray reads is the map filtered to the solid angle the ray stands
for, Omega_ray = 1 / (n_c pdf_cos + n_m pdf_map) sr (1 / (N pdf) for the balance
heuristic's combined density), from a MIP pyramid (radiance_pyramid: each level
the solid-angle-weighted mean of 2 x 2 texels below, so every level keeps the
map's irradiance): level = clamp(0.5 log2(Omega_ray / Omega_texel), 0, top), with
Omega_texel = (2 pi / W)(pi / H) sin(theta) the level-0 texel's solid angle; bilinear
within a level (longitude wraps), linear between the two nearest levels, level 0
read at the nearest pixel. Two bounds keep the filter from adding light:
Omega_ray uses the largest map pdf among the texels the lookup reads
(map_pdf_bounds), so a ray beside a sun does not read the sun blurred into its
footprint (light the map's own rays count already); and Omega_ray is at most the
square of the ray's elevation above the patch's horizon, so the footprint does not
reach below it (light the patch cannot see). The sampling CDF stays on level 0, so
the draw is exactly the map's; only the radiance looked up is filtered. That lowers
the noise of fine texture (the cosine rays read its local mean), at the cost of a
bias where the map has structure at the footprint's scale, kept small by the two
bounds (docs/textures-and-domes.md). MAP_FILTERING = False reads the nearest pixel:
the unbiased estimate for the piecewise-constant map.

Each strategy's estimate is a mean of independent samples
(for random rays), so its variance is ``noise.variance_of_mean`` of them; the
pass returns their sum, which warprad.noise adds to each patch's variance. As
for the form factors, the estimate is per visible area (buried parts left out).
"""

from dataclasses import dataclass

import numpy as np
import warp as wp
from pxr import UsdLux

from .images import read_texture_image
from .noise import variance_of_mean
from .raytrace import PatchGeometry, RayScene, patch_point, row_patch
from .sampling import (
    DOME_COSINE_STREAM,
    DOME_MAP_STREAM,
    SAMPLERS,
    cosine_direction,
    rotated_sample,
    sequence_rotation,
)
from .warp_setup import FORWARD_ONLY, RAYS_PER_LAUNCH, concatenated_row_ranges, row_list

wp.set_module_options(FORWARD_ONLY)

# Escaping rays read the map filtered to their solid angle (sky_radiance); False reads the nearest pixel.
MAP_FILTERING = True
HANDLED_ATTRIBUTES = ("inputs:texture:file", "inputs:texture:format")
LATLONG_FORMATS = ("latlong", "automatic")
# Row-vector rotation of +90 degrees about X: the dome's +Y pole onto +Z.
POLE_Y_TO_Z = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


@dataclass
class TexturedDome:
    """A dome light's lat-long radiance map and its orientation."""

    radiance: np.ndarray  # (H, W, 3) float32 radiance (working colour space), row 0 at the top pole
    to_world: np.ndarray  # (3, 3) orthogonal: world direction (column) = to_world @ dome-frame direction
    prim_path: str
    texture_path: str


@wp.struct
class DomeMap:
    """A lat-long radiance map as the sky kernel reads it, with its sampling distribution."""

    radiance: wp.array(dtype=wp.vec3)  # the MIP pyramid (radiance_pyramid), level 0 first: (H W,) row-major
    level_offsets: wp.array(dtype=int)  # each level's first texel in ``radiance``
    level_widths: wp.array(dtype=int)
    level_heights: wp.array(dtype=int)
    top_level: int  # the coarsest level; 0 reads level 0 at the nearest pixel (no filtering)
    density_bound: wp.array(dtype=float)  # per pyramid texel: the map pdf's maximum around it (1/sr), map_pdf_bounds
    pixel_probability: wp.array(dtype=float)  # (H W,) probability of drawing each pixel
    row_cdf: wp.array(dtype=float)  # (H,) cumulative probability of the rows
    column_cdf: wp.array(dtype=float)  # (H W,) cumulative probability within each row
    width: int
    height: int
    to_dome: wp.mat33  # dome-frame direction = to_dome @ world direction
    to_world: wp.mat33


@wp.func
def search_cdf(cdf: wp.array(dtype=float), first: int, count: int, u: float) -> int:
    """The first position k in cdf[first:first + count] whose value is >= u (binary search)."""
    lo = int(0)
    hi = count - 1
    while lo < hi:
        mid = (lo + hi) // 2
        if cdf[first + mid] < u:
            lo = mid + 1
        else:
            hi = mid
    return lo


@wp.func
def map_pdf(sky: DomeMap, pixel: int, sin_theta: float) -> float:
    """Solid-angle pdf of the map strategy at a direction in ``pixel`` at polar angle theta (1/sr)."""
    scale = float(sky.width * sky.height) / (2.0 * wp.pi * wp.pi)
    return sky.pixel_probability[pixel] * scale / wp.max(sin_theta, 1.0e-7)


@wp.func
def bilinear_texel(sky: DomeMap, level: int, u: float, v: float) -> wp.vec3:
    """Level ``level`` of the pyramid at map coordinates (u, v) in [0, 1]^2, bilinear between texel centres:
    longitude wraps around, latitude is clamped at the poles."""
    width = sky.level_widths[level]
    height = sky.level_heights[level]
    offset = sky.level_offsets[level]
    x = u * float(width) - 0.5
    y = v * float(height) - 0.5
    x0 = wp.floor(x)
    y0 = wp.floor(y)
    fx = x - x0
    fy = y - y0
    c0 = int(x0) % width
    if c0 < 0:
        c0 += width
    c1 = (c0 + 1) % width
    r0 = wp.clamp(int(y0), 0, height - 1)
    r1 = wp.clamp(int(y0) + 1, 0, height - 1)
    top = sky.radiance[offset + r0 * width + c0] * (1.0 - fx) + sky.radiance[offset + r0 * width + c1] * fx
    bottom = sky.radiance[offset + r1 * width + c0] * (1.0 - fx) + sky.radiance[offset + r1 * width + c1] * fx
    return top * (1.0 - fy) + bottom * fy


@wp.func
def sky_radiance(
    sky: DomeMap, pixel: int, d: wp.vec3, cos_t: float, cosine_rays: float, map_rays: float, pdf: float
) -> wp.vec3:
    """The map's radiance towards world direction ``d`` (in level-0 ``pixel``), filtered to the solid angle the ray
    stands for (module docstring): ``cos_t`` its cosine at the patch, ``pdf`` the map strategy's pdf there (1/sr),
    ``cosine_rays`` and ``map_rays`` each strategy's rays per patch. Without levels above 0, the nearest pixel."""
    if sky.top_level == 0:
        return sky.radiance[pixel]
    local = wp.normalize(sky.to_dome * d)
    u = (wp.pi - wp.atan2(local[0], local[2])) / (2.0 * wp.pi)
    v = wp.acos(wp.clamp(local[1], -1.0, 1.0)) / wp.pi
    sin_t = wp.sqrt(wp.max(0.0, 1.0 - local[1] * local[1]))
    texel = (2.0 * wp.pi / float(sky.width)) * (wp.pi / float(sky.height)) * wp.max(sin_t, 1.0e-7)
    cosine_density = cosine_rays * cos_t / wp.pi
    # the footprint stays above the patch's horizon (its side at most the ray's elevation): what lies below
    # is not lit by the patch, and blurring it in would add light the patch cannot see
    elevation = wp.asin(wp.clamp(cos_t, 0.0, 1.0))
    horizon = elevation * elevation
    ray_solid_angle = wp.min(1.0 / (cosine_density + map_rays * pdf), horizon)
    level = wp.clamp(0.5 * wp.log2(wp.max(ray_solid_angle / texel, 1.0e-30)), 0.0, float(sky.top_level))
    # Where the map strategy sends its rays close by (a sun next to this ray), this ray stands for less sky:
    # the footprint is shrunk until the densest map pdf among the texels it reads gives it a level no higher.
    # Otherwise a cosine ray beside a sun would read the sun blurred into its footprint, light the map's own
    # rays already count.
    for _ in range(sky.top_level + 1):
        reads = wp.min(int(level) + 1, sky.top_level)
        width = sky.level_widths[reads]
        height = sky.level_heights[reads]
        column = wp.clamp(int(u * float(width)), 0, width - 1)
        row = wp.clamp(int(v * float(height)), 0, height - 1)
        bound = sky.density_bound[sky.level_offsets[reads] + row * width + column]
        shrunk = wp.min(1.0 / (cosine_density + map_rays * wp.max(pdf, bound)), horizon)
        bounded = wp.clamp(0.5 * wp.log2(wp.max(shrunk / texel, 1.0e-30)), 0.0, float(sky.top_level))
        if bounded >= level:
            break
        level = bounded
    below = wp.min(int(level), sky.top_level)
    above = wp.min(below + 1, sky.top_level)
    blend = level - float(below)
    # level 0 is read as the piecewise-constant map the sampling CDF describes: no light leaks into pixels
    # the map strategy never draws (beside a sun), where only the cosine rays would find it
    lower = sky.radiance[pixel]
    if below > 0:
        lower = bilinear_texel(sky, below, u, v)
    return lower * (1.0 - blend) + bilinear_texel(sky, above, u, v) * blend


@wp.func
def pixel_towards(sky: DomeMap, d: wp.vec3) -> int:
    """The map pixel a world direction ``d`` reads (OpenEXR lat-long in the dome's frame)."""
    local = wp.normalize(sky.to_dome * d)
    latitude = wp.asin(wp.clamp(local[1], -1.0, 1.0))
    longitude = wp.atan2(local[0], local[2])
    u = (wp.pi - longitude) / (2.0 * wp.pi)
    v = (0.5 * wp.pi - latitude) / wp.pi
    column = wp.clamp(int(u * float(sky.width)), 0, sky.width - 1)
    row = wp.clamp(int(v * float(sky.height)), 0, sky.height - 1)
    return row * sky.width + column


def radiance_towards(uniform_radiance, textured_domes, directions) -> np.ndarray:
    """(n, 3) radiance the domes send back along world ``directions`` (n, 3): the uniform domes' radiance
    (``Scene.dome_radiance``, or None) plus each TexturedDome's texel in that direction, read as
    pixel_towards reads the map (OpenEXR lat-long in the dome's frame, nearest texel)."""
    out = np.zeros((len(directions), 3))
    if uniform_radiance is not None:
        out += np.asarray(uniform_radiance, dtype=np.float64).reshape(-1)[:3]
    for dome in textured_domes:
        local = directions @ dome.to_world  # rows: to_world.T @ d
        local /= np.linalg.norm(local, axis=1, keepdims=True)
        latitude = np.arcsin(np.clip(local[:, 1], -1.0, 1.0))
        longitude = np.arctan2(local[:, 0], local[:, 2])
        height, width = dome.radiance.shape[:2]
        column = np.clip(((np.pi - longitude) / (2.0 * np.pi) * width).astype(int), 0, width - 1)
        row = np.clip(((0.5 * np.pi - latitude) / np.pi * height).astype(int), 0, height - 1)
        out += dome.radiance[row, column]
    return out


@wp.func
def balanced_sample(sky: DomeMap, pixel: int, d: wp.vec3, cos_t: float, sin_t: float, n_c: float, n_m: float):
    """One sky ray's estimate of the patch's irradiance / pi, as either strategy draws it (balance heuristic):
    n_c pdf_c + n_m pdf_m (x pi) is the combined density of the patch's rays, and each ray stands for the
    solid angle 1 / (n_c pdf_c + n_m pdf_m)."""
    pdf = map_pdf(sky, pixel, sin_t)
    density = n_c * cos_t + wp.pi * n_m * pdf
    return sky_radiance(sky, pixel, d, cos_t, n_c, n_m, pdf) * (cos_t / density)


@wp.kernel
def dome_sky_light(
    geo: PatchGeometry,
    sky: DomeMap,
    seed: int,
    sampler: int,
    cosine_rays: int,
    map_rays: int,
    first: int,
    rows: wp.array(dtype=wp.int32),
    cosine_sum: wp.array(dtype=wp.vec3),
    cosine_square: wp.array(dtype=wp.vec3),
    map_sum: wp.array(dtype=wp.vec3),
    map_square: wp.array(dtype=wp.vec3),
):
    """Per patch, each strategy's sum of sample contributions L cos V / (n_c cos + pi n_m pdf_map), and of
    their squares. ``rows``: the patch of each row of the launch (empty: row i is patch i)."""
    local = wp.tid()
    i = row_patch(rows, first + local)
    n = geo.normals[i]
    zero = wp.vec3(0.0)
    cosine_sum[local] = zero
    cosine_square[local] = zero
    map_sum[local] = zero
    map_square[local] = zero
    if wp.length_sq(n) == 0.0:
        return
    a = geo.corner0[i]
    t = wp.normalize(geo.corner1[i] - a)
    b = wp.cross(n, t)
    n_c = float(cosine_rays)
    n_m = float(map_rays)
    total = zero
    square = zero
    stream = seed + DOME_COSINE_STREAM
    r1, r2, r3, r4 = sequence_rotation(stream, geo.seed_keys[i])
    for r in range(cosine_rays):
        u = rotated_sample(sampler, r1, r2, r3, r4, stream ^ geo.seed_keys[i], r, cosine_rays)
        p, n, t = patch_point(geo, i, u[0], u[1])  # a cluster's member and its own frame (warprad.clusters)
        b = wp.cross(n, t)
        d = cosine_direction(u[2], u[3], n, t, b)
        cos_t = wp.dot(n, d)
        if cos_t > 0.0:
            if not wp.mesh_query_ray_anyhit(geo.mesh, p + n * geo.ray_offset, d, geo.max_distance):
                pixel = pixel_towards(sky, d)
                local_d = wp.normalize(sky.to_dome * d)
                sin_t = wp.sqrt(wp.max(0.0, 1.0 - local_d[1] * local_d[1]))
                sample = balanced_sample(sky, pixel, d, cos_t, sin_t, n_c, n_m)
                total += sample
                square += wp.cw_mul(sample, sample)
    cosine_sum[local] = total
    cosine_square[local] = square
    if map_rays == 0:
        return
    total = zero
    square = zero
    stream = seed + DOME_MAP_STREAM
    r1, r2, r3, r4 = sequence_rotation(stream, geo.seed_keys[i])
    for r in range(map_rays):
        u = rotated_sample(sampler, r1, r2, r3, r4, stream ^ geo.seed_keys[i], r, map_rays)
        p, n, t = patch_point(geo, i, u[0], u[1])
        # a row by its probability, then a column within it; each draw's position in its CDF bin places
        # the direction uniformly within the pixel
        row = search_cdf(sky.row_cdf, 0, sky.height, u[2])
        row_lo = float(0.0)
        if row > 0:
            row_lo = sky.row_cdf[row - 1]
        in_row = wp.clamp((u[2] - row_lo) / wp.max(sky.row_cdf[row] - row_lo, 1.0e-12), 0.0, 1.0)
        start = row * sky.width
        column = search_cdf(sky.column_cdf, start, sky.width, u[3])
        column_lo = float(0.0)
        if column > 0:
            column_lo = sky.column_cdf[start + column - 1]
        in_column = wp.clamp((u[3] - column_lo) / wp.max(sky.column_cdf[start + column] - column_lo, 1.0e-12), 0.0, 1.0)
        pixel = start + column
        if sky.pixel_probability[pixel] <= 0.0:
            continue
        theta = wp.pi * (float(row) + in_row) / float(sky.height)
        longitude = wp.pi - 2.0 * wp.pi * (float(column) + in_column) / float(sky.width)
        sin_t = wp.sin(theta)
        local_d = wp.vec3(sin_t * wp.sin(longitude), wp.cos(theta), sin_t * wp.cos(longitude))
        d = wp.normalize(sky.to_world * local_d)
        cos_t = wp.dot(n, d)
        if cos_t > 0.0:
            if not wp.mesh_query_ray_anyhit(geo.mesh, p + n * geo.ray_offset, d, geo.max_distance):
                sample = balanced_sample(sky, pixel, d, cos_t, sin_t, n_c, n_m)
                total += sample
                square += wp.cw_mul(sample, sample)
    map_sum[local] = total
    map_square[local] = square


def dome_incident(
    dome: TexturedDome,
    ray_scene: RayScene,
    covered,
    rays_per_patch: int,
    seed: int,
    sampler: str = "sobol",
    filtered: bool | None = None,
    rows=None,
):
    """((n, 3) incident radiance H from the dome per patch, per visible area; (n, 3) its estimate's variance).

    ``rays_per_patch`` is split evenly between the two strategies; ``covered``: each patch's buried fraction or None;
    ``filtered``: read the map filtered to each ray's solid angle (default MAP_FILTERING) or at the nearest pixel;
    ``rows``: only these patches (row r is patch rows[r], ``covered`` still per patch), each with the rays it
    casts in a full pass.
    """
    dev = ray_scene.device
    count = ray_scene.count if rows is None else len(rows)
    launch_rows = row_list(rows, dev)
    sky = _kernel_map(dome, dev, MAP_FILTERING if filtered is None else filtered)
    if sky is None:  # a black map: nothing arrives
        return np.zeros((count, 3)), np.zeros((count, 3))
    map_rays = rays_per_patch // 2
    cosine_rays = max(1, rays_per_patch - map_rays)

    def light(lo, hi):
        outputs = [wp.zeros(hi - lo, dtype=wp.vec3, device=dev) for _ in range(4)]
        inputs = [ray_scene.geometry, sky, int(seed), SAMPLERS.index(sampler), cosine_rays, map_rays, lo, launch_rows]
        wp.launch(dome_sky_light, dim=hi - lo, inputs=inputs, outputs=outputs, device=dev)
        return tuple(o.numpy() for o in outputs)

    per_launch = max(1, RAYS_PER_LAUNCH // max(1, rays_per_patch))
    parts = concatenated_row_ranges(dev, __name__, count, per_launch, light)
    c_sum, c_square, m_sum, m_square = (part.astype(np.float64) for part in parts)
    # each strategy's estimate is the mean of its n samples X = n x contribution
    variance = variance_of_mean(c_sum, cosine_rays * c_square, cosine_rays)
    if map_rays:
        variance += variance_of_mean(m_sum, map_rays * m_square, map_rays)
    visible = np.ones(ray_scene.count) if covered is None else 1.0 - np.asarray(covered, dtype=np.float64)
    if rows is not None:
        visible = visible[rows]
    seen, part = (visible > 0)[:, None], np.maximum(visible, 1e-12)[:, None]
    return (c_sum + m_sum) / part * seen, variance / part**2 * seen


def radiance_pyramid(radiance: np.ndarray):
    """The MIP pyramid of an (H, W, 3) lat-long map (row 0 at the top pole), as the sky kernel reads it.

    Returns (texels (sum of H_l W_l, 3) float32, level by level, each row-major; offsets, widths, heights: (levels,)
    int32). Level 0 is the map. Each level above halves both sides, while both are even (a 2^k x 2^(k+1) map goes
    down to 1 x 2): a texel is the mean of its 2 x 2 texels below weighted by sin(theta) at their row's centre.
    Within a level that is proportional to a texel's exact solid angle, (2 pi / W_l)(cos theta_top - cos
    theta_bottom), and two rows' bands add up to their parent's, so every level has the map's
    solid-angle-weighted mean radiance (its irradiance from every direction at once), and each texel is the
    exact-area mean of the level-0 pixels under it.
    """
    level = np.asarray(radiance, dtype=np.float64)
    levels = [level]
    while level.shape[0] % 2 == 0 and level.shape[1] % 2 == 0 and level.shape[0] > 1 and level.shape[1] > 1:
        h, w = level.shape[:2]
        sin_theta = np.sin(np.pi * (np.arange(h) + 0.5) / h)
        weighted = (level * sin_theta[:, None, None]).reshape(h // 2, 2, w // 2, 2, 3).sum(axis=(1, 3))
        level = weighted / (2.0 * sin_theta.reshape(h // 2, 2).sum(axis=1))[:, None, None]
        levels.append(level)
    heights = np.array([lv.shape[0] for lv in levels], dtype=np.int32)
    widths = np.array([lv.shape[1] for lv in levels], dtype=np.int32)
    offsets = np.concatenate([[0], np.cumsum(heights * widths)[:-1]]).astype(np.int32)
    texels = np.concatenate([lv.reshape(-1, 3) for lv in levels]).astype(np.float32)
    return texels, offsets, widths, heights


def map_pdf_bounds(texels, offsets, widths, heights) -> np.ndarray:
    """Per texel of a radiance_pyramid: the largest summed RGB of the level-0 pixels under it and its 8 neighbours
    at its level (longitude wraps, latitude stops at the poles): a bound on the map strategy's pdf, which is
    proportional to the summed RGB (map_pdf), over every texel a bilinear lookup in that texel reads."""
    brightness = np.asarray(texels, dtype=np.float64).sum(axis=1)
    level0 = brightness[: widths[0] * heights[0]].reshape(heights[0], widths[0])
    bounds, largest = [], level0
    for k in range(len(offsets)):
        if k:
            h, w = int(heights[k]), int(widths[k])
            largest = largest.reshape(h, 2, w, 2).max(axis=(1, 3))
        padded = np.pad(largest, ((1, 1), (0, 0)), mode="edge")
        rows = np.maximum(np.maximum(padded[:-2], padded[1:-1]), padded[2:])
        bounds.append(np.maximum(np.maximum(np.roll(rows, 1, axis=1), rows), np.roll(rows, -1, axis=1)).reshape(-1))
    return np.concatenate(bounds)


def _kernel_map(dome: TexturedDome, device, filtered: bool):
    """The map's pyramid (level 0 alone unless ``filtered``) and its sampling CDFs on ``device``; None when it is
    black everywhere."""
    h, w = dome.radiance.shape[:2]
    radiance = np.maximum(dome.radiance.astype(np.float64), 0.0)
    sin_theta = np.sin(np.pi * (np.arange(h) + 0.5) / h)
    weight = radiance.sum(axis=2) * sin_theta[:, None]
    total = weight.sum()
    if not total > 0:
        return None
    row_weight = weight.sum(axis=1)
    row_cdf = np.cumsum(row_weight) / total
    safe_rows = np.where(row_weight > 0, row_weight, 1.0)[:, None]
    column_cdf = np.where(row_weight[:, None] > 0, np.cumsum(weight, axis=1) / safe_rows, (np.arange(w) + 1.0) / w)
    texels, offsets, widths, heights = radiance_pyramid(radiance)
    if not filtered:
        texels, offsets, widths, heights = texels[: h * w], offsets[:1], widths[:1], heights[:1]
    sky = DomeMap()
    sky.radiance = wp.array(texels, dtype=wp.vec3, device=device)
    sky.level_offsets = wp.array(offsets, dtype=int, device=device)
    sky.level_widths = wp.array(widths, dtype=int, device=device)
    sky.level_heights = wp.array(heights, dtype=int, device=device)
    sky.top_level = len(offsets) - 1
    bound = map_pdf_bounds(texels, offsets, widths, heights) * (w * h / (2.0 * np.pi**2 * total))
    sky.density_bound = wp.array(bound.astype(np.float32), dtype=float, device=device)
    sky.pixel_probability = wp.array((weight / total).reshape(-1).astype(np.float32), dtype=float, device=device)
    sky.row_cdf = wp.array(row_cdf.astype(np.float32), dtype=float, device=device)
    sky.column_cdf = wp.array(column_cdf.reshape(-1).astype(np.float32), dtype=float, device=device)
    sky.width, sky.height = int(w), int(h)
    sky.to_world = wp.mat33(*dome.to_world.astype(np.float32).reshape(-1))
    sky.to_dome = wp.mat33(*dome.to_world.T.astype(np.float32).reshape(-1))
    return sky


def is_dome(prim) -> bool:
    return prim.IsA(UsdLux.DomeLight) or prim.IsA(UsdLux.DomeLight_1)


def read_textured_dome(
    prim, world, stage_up_axis: str, radiance, time_code, warnings, max_megapixels
) -> TexturedDome | None:
    """The dome's map x ``radiance`` (its light_radiance, (3,)), oriented; None when it has no readable texture
    (then it is a uniform dome of ``radiance``: a warning says why, where a texture was authored)."""
    light = UsdLux.DomeLight_1(prim) if prim.IsA(UsdLux.DomeLight_1) else UsdLux.DomeLight(prim)
    asset = light.GetTextureFileAttr().Get(time_code)
    if asset is None or not asset.path:
        return None
    path = prim.GetPath()
    texture_format = str(light.GetTextureFormatAttr().Get(time_code) or "automatic")
    if texture_format not in LATLONG_FORMATS:
        warnings.append(
            f"{path}: texture:format '{texture_format}' is not supported (only latlong); the dome is uniform"
        )
        return None
    if not asset.resolvedPath:
        warnings.append(f"{path}: dome texture {asset.path} not found; the dome is uniform")
        return None
    file_attr = light.GetTextureFileAttr()
    colour_space = str(file_attr.GetColorSpace()) if file_attr.HasColorSpace() else "auto"
    image_warnings = []
    pixels = read_texture_image(asset.resolvedPath, colour_space, image_warnings, max_megapixels)
    warnings.extend(f"{path}: {w}" for w in image_warnings)
    if pixels is None:
        return None
    if texture_format == "automatic" and pixels.shape[1] != 2 * pixels.shape[0]:
        warnings.append(
            f"{path}: texture {asset.path} is {pixels.shape[1]} x {pixels.shape[0]}, read as lat-long "
            "(texture:format automatic; a lat-long map is 2:1)"
        )
    to_world = dome_orientation(prim, world, stage_up_axis, time_code)
    rgb = pixels[..., :3] * np.asarray(radiance, dtype=np.float32)[None, None, :]
    return TexturedDome(rgb.astype(np.float32), to_world, str(path), asset.resolvedPath)


def dome_orientation(prim, world, stage_up_axis: str, time_code) -> np.ndarray:
    """(3, 3) orthogonal matrix taking a dome-frame direction (column) to world space."""
    pole = np.eye(3)
    if prim.IsA(UsdLux.DomeLight_1):
        attr = UsdLux.DomeLight_1(prim).GetPoleAxisAttr()
        axis = str(attr.Get(time_code)) if attr and attr.HasValue() else "scene"
        if axis == "Z" or (axis == "scene" and stage_up_axis == "Z"):
            pole = POLE_Y_TO_Z
    linear = pole @ np.asarray(world, dtype=np.float64)[:3, :3]  # row vectors: dome frame -> world
    u, _, vt = np.linalg.svd(linear)
    rotation = u @ vt  # its orthogonal part (polar decomposition)
    return rotation.T  # for column vectors
