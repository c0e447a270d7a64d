"""Light from outside the scene: UsdLux DomeLights (sky) and DistantLights (suns).

Both become an incident radiance H_ext per patch and channel (radiance units,
irradiance / pi) that the solver adds as ``rho * H_ext`` to the emission:

- uniform dome: H = L_dome x the fraction of the patch's cosine-weighted rays
  that escape the scene, i.e. the same rays as its form factors (no extra cost);
- textured dome: a sky pass of its own per dome (warprad.dome, ``dome_rays_per_patch``);
- sun: H = E_sun / pi x mean over shadow rays of cos(theta) x visibility, the
  rays spread over the patch and the sun's disk (``sun_rays_per_patch``).

A scene with neither costs nothing here.
"""

import numpy as np
import warp as wp

from .dome import dome_incident
from .noise import variance_of_mean
from .raytrace import PatchGeometry, RayScene, patch_point, row_patch
from .sampling import SAMPLERS, SUN_STREAM, rotated_sample, sequence_rotation
from .settings import BakeSettings
from .warp_setup import FORWARD_ONLY, RAYS_PER_LAUNCH, concatenated_row_ranges, row_list

wp.set_module_options(FORWARD_ONLY)


@wp.kernel
def sun_exposure(
    geo: PatchGeometry,
    seed: int,
    sampler: int,
    rays: int,
    to_light: wp.vec3,
    cos_half_angle: float,
    first: int,
    rows: wp.array(dtype=wp.int32),
    exposure: wp.array(dtype=float),
    exposure_square: wp.array(dtype=float),
):
    """``rows``: the patch of each row of the launch (empty: row i is patch i)."""
    local = wp.tid()
    i = row_patch(rows, first + local)
    n = geo.normals[i]
    if wp.length_sq(n) == 0.0:
        exposure[local] = 0.0
        exposure_square[local] = 0.0
        return
    stream = seed + SUN_STREAM
    r1, r2, r3, r4 = sequence_rotation(stream, geo.seed_keys[i])
    # A frame around the sun direction for sampling its disk.
    helper = wp.vec3(1.0, 0.0, 0.0)
    if wp.abs(to_light[0]) > 0.9:
        helper = wp.vec3(0.0, 1.0, 0.0)
    t = wp.normalize(wp.cross(helper, to_light))
    b = wp.cross(to_light, t)
    total = float(0.0)
    square = float(0.0)
    for r in range(rays):
        u = rotated_sample(sampler, r1, r2, r3, r4, stream ^ geo.seed_keys[i], r, rays)
        p, n, _tangent = patch_point(geo, i, u[0], u[1])
        cos_t = 1.0 - u[2] * (1.0 - cos_half_angle)
        sin_t = wp.sqrt(wp.max(0.0, 1.0 - cos_t * cos_t))
        phi = 2.0 * wp.pi * u[3]
        d = wp.normalize(cos_t * to_light + sin_t * wp.cos(phi) * t + sin_t * wp.sin(phi) * b)
        facing = wp.dot(n, d)
        if facing > 0.0:
            if not wp.mesh_query_ray_anyhit(geo.mesh, p + n * geo.ray_offset, d, geo.max_distance):
                total += facing
                square += facing * facing
    exposure[local] = total / float(rays)
    exposure_square[local] = square / float(rays)


def external_incident(scene, patches, ff, ray_scene: RayScene, settings: BakeSettings):
    """((n, 3) incident radiance from the domes and the suns, (n, 3) the variance of the suns' and textured domes'
    estimates), both None when there are none. The uniform dome's noise is the form-factor rays' own (warprad.noise).

    Each sun casts ``settings.sun_rays_per_patch`` shadow rays a patch, each textured dome
    ``settings.dome_rays_per_patch`` rays, drawn by ``settings.sampler``."""
    exposures, domes = sun_exposures(scene, ray_scene, settings), textured_dome_light(scene, ff, ray_scene, settings)
    return incident_from_exposures(scene, patches.count, ff.escaped, exposures, settings.sun_rays_per_patch, domes)


def sun_exposures(scene, ray_scene: RayScene, settings: BakeSettings, rows=None) -> list:
    """Per sun of ``scene.distant_lights``: ((n,) mean cos(theta) x visibility, (n,) mean of its square).

    Geometry only: what the sun's colour and intensity multiply (incident_from_exposures). ``rows``: only these
    patches (the arrays' row r is patch rows[r]), each with the rays it casts in a full pass.
    """
    rays, seed, sampler = settings.sun_rays_per_patch, settings.seed, settings.sampler
    return [_sun_exposure(ray_scene, sun, rays, seed, sampler, rows) for sun in scene.distant_lights]


def textured_dome_light(scene, ff, ray_scene: RayScene, settings: BakeSettings, rows=None) -> list:
    """Per textured dome of ``scene.textured_domes``: ((n, 3) its incident radiance, (n, 3) that estimate's
    variance). ``rows``: only these patches (row r is patch rows[r]; ``ff`` the whole bake's)."""
    rays, seed, sampler = settings.dome_rays_per_patch, settings.seed, settings.sampler
    return [dome_incident(dome, ray_scene, ff.covered, rays, seed, sampler, rows=rows) for dome in scene.textured_domes]


def incident_from_exposures(scene, count: int, escaped, exposures, sun_rays_per_patch: int, domes=()):
    """``external_incident`` from the rays' escaped fraction (n,), the suns' ``exposures`` and the textured
    ``domes``' light: linear in the uniform dome's radiance and the suns' irradiance."""
    if scene.dome_radiance is None and not scene.distant_lights and not scene.textured_domes:
        return None, None
    incident, variance = np.zeros((count, 3)), np.zeros((count, 3))
    if scene.dome_radiance is not None:
        incident += escaped[:, None].astype(np.float64) * scene.dome_radiance[None, :]
    for light, light_variance in domes:
        incident += light
        variance += light_variance
    for sun, (exposure, square) in zip(scene.distant_lights, exposures):
        incident += exposure[:, None] * sun.irradiance[None, :] / np.pi
        # the mean of sun_rays_per_patch independent rays' cos x visibility
        variance += (
            variance_of_mean(exposure, square, sun_rays_per_patch)[:, None] * (sun.irradiance[None, :] / np.pi) ** 2
        )
    return incident, variance


def _sun_exposure(ray_scene: RayScene, sun, rays_per_patch: int, seed: int, sampler: str, rows=None):
    """((n,) mean cos(theta) x visibility of each patch (of ``rows``, or all) towards the sun's disk, (n,) mean
    of its square), row ranges on every core."""
    dev = ray_scene.device
    launch_rows = row_list(rows, dev)

    def expose(lo, hi):
        exposure, square = wp.zeros(hi - lo, dtype=float, device=dev), wp.zeros(hi - lo, dtype=float, device=dev)
        inputs = [
            ray_scene.geometry,
            seed,
            SAMPLERS.index(sampler),
            rays_per_patch,
            wp.vec3(*sun.to_light),
            sun.cos_half_angle,
            lo,
            launch_rows,
        ]
        wp.launch(sun_exposure, dim=hi - lo, inputs=inputs, outputs=[exposure, square], device=dev)
        return exposure.numpy(), square.numpy()

    per_launch = max(1, RAYS_PER_LAUNCH // max(1, rays_per_patch))
    count = ray_scene.count if rows is None else len(rows)
    return tuple(part.astype(np.float64) for part in concatenated_row_ranges(dev, __name__, count, per_launch, expose))
