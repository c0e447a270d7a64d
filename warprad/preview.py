"""Render the bake from the stage's camera with a Warp ray-cast kernel.

Each pixel's primary ray finds the closest patch on the ray surface; its
colour interpolates the patch's three Cohen-Greenberg vertex values with the
hit point's barycentrics on the patch; back faces are see-through (surfaces
are one-sided, and a doubleSided face shows its twin), so a closed room can be
looked into from an outside camera. The
image is tone-mapped like displayColor (linear x display scale, clipped) and
then sRGB-encoded. Where a primary ray leaves the scene, the pixel shows the
domes' radiance in that direction (tone-mapped the same way). Without a camera, an
automatic three-quarter view frames the scene's bounding sphere.
"""

import math

import numpy as np
import warp as wp

from .dome import radiance_towards
from .raytrace import PatchGeometry, is_cluster, locate, patch_at, ray_point
from .scene import Camera
from .warp_setup import FORWARD_ONLY

wp.set_module_options(FORWARD_ONLY)

MAX_BACK_FACES = 8  # back faces a primary ray may pass through before it gives up


@wp.kernel
def render_radiosity(
    geo: PatchGeometry,
    corner_value0: wp.array(dtype=wp.vec3),
    corner_value1: wp.array(dtype=wp.vec3),
    corner_value2: wp.array(dtype=wp.vec3),
    point_value: wp.array(dtype=wp.vec3),
    back_offset: int,
    position: wp.vec3,
    forward: wp.vec3,
    right: wp.vec3,
    up: wp.vec3,
    tan_half_width: float,
    tan_half_height: float,
    max_distance: float,
    skip_distance: float,
    image: wp.array2d(dtype=wp.vec3),
    sky_direction: wp.array2d(dtype=wp.vec3),
):
    """``point_value``: the scene points' values (clusters' per-point shading), then where doubleSided faces
    cluster the back side's, ``back_offset`` on (0 otherwise)."""
    y, x = wp.tid()
    height = image.shape[0]
    width = image.shape[1]
    sx = (2.0 * (float(x) + 0.5) / float(width) - 1.0) * tan_half_width
    sy = (1.0 - 2.0 * (float(y) + 0.5) / float(height)) * tan_half_height
    d = wp.normalize(forward + sx * right + sy * up)
    origin = position
    remaining = max_distance
    colour = wp.vec3(0.0)
    for _layer in range(MAX_BACK_FACES):
        query = wp.mesh_query_ray(geo.mesh, origin, d, remaining)
        if not query.result:
            sky_direction[y, x] = d  # the sky shows here: its radiance along d
            break
        f = patch_at(geo, query.face, query.u, query.v)
        if f >= 0 and query.sign <= 0.0:
            f = geo.twins[f]
        if f >= 0 and is_cluster(geo, f):  # a cluster: its source points' values on the source triangle hit
            t = geo.ray_source_triangle[query.face]
            wa = query.u
            wb = query.v
            first = geo.ray_first_patch[query.face]
            if first < 0:  # a region's triangle: the located one under the hit
                located, wa, wb = locate(geo, -1 - first, ray_point(geo, query.face, query.u, query.v))
                t = -1
                if located >= 0:
                    t = geo.located_triangle[located]
            if t >= 0:
                offset = int(0)
                if query.sign <= 0.0:  # a doubleSided cluster's back: the back side's values
                    offset = back_offset
                colour = (
                    point_value[offset + geo.source_triangles[3 * t]] * wa
                    + point_value[offset + geo.source_triangles[3 * t + 1]] * wb
                    + point_value[offset + geo.source_triangles[3 * t + 2]] * (1.0 - wa - wb)
                )
                break
        if f >= 0:
            w = patch_weights(geo, f, origin + d * query.t)
            colour = corner_value0[f] * w[0] + corner_value1[f] * w[1] + corner_value2[f] * w[2]
            break
        # Surfaces are one-sided: look through back faces (into a closed room from outside).
        step = query.t + skip_distance
        origin = origin + d * step
        remaining = remaining - step
    image[y, x] = colour


@wp.func
def patch_weights(geo: PatchGeometry, f: int, x: wp.vec3) -> wp.vec3:
    """Barycentric weights of point ``x`` on patch ``f``'s corners (a third each if it is degenerate)."""
    a = geo.corner0[f]
    e1 = geo.corner1[f] - a
    e2 = geo.corner2[f] - a
    r = x - a
    d11, d12, d22 = wp.dot(e1, e1), wp.dot(e1, e2), wp.dot(e2, e2)
    det = d11 * d22 - d12 * d12
    if det <= 0.0:
        return wp.vec3(1.0 / 3.0)
    w1 = (d22 * wp.dot(r, e1) - d12 * wp.dot(r, e2)) / det
    w2 = (d11 * wp.dot(r, e2) - d12 * wp.dot(r, e1)) / det
    return wp.vec3(1.0 - w1 - w2, w1, w2)


def auto_camera(lo, hi, up_axis="Y") -> Camera:
    centre, radius = 0.5 * (lo + hi), 0.5 * float(np.linalg.norm(hi - lo)) or 1.0
    up = np.array([0.0, 0.0, 1.0]) if up_axis == "Z" else np.array([0.0, 1.0, 0.0])
    side = np.array([1.0, 0.0, 0.0])
    depth = np.cross(side, up)
    view = _unit(0.6 * side + 0.45 * up - 1.0 * depth)  # from the camera towards the scene is -view
    half_fov = math.radians(20.0)
    forward = -view
    right = _unit(np.cross(forward, up))
    return Camera(
        centre + view * radius / math.sin(half_fov),
        forward,
        np.cross(right, forward),
        right,
        math.tan(half_fov),
        math.tan(half_fov),
    )


def _unit(v):
    return v / np.linalg.norm(v)


def render_preview(result, resolution=512) -> np.ndarray:
    """The preview as (H, W, 3) uint8 sRGB."""
    rs = result.ray_scene
    scene = result.scene
    camera = scene.camera or auto_camera(*scene.bounds(), scene.up_axis)
    width = int(resolution)
    height = max(1, int(round(width * camera.tan_half_height / camera.tan_half_width)))
    if rs is None:  # a stage where nothing emits (pipeline._dark_result): black, no rays
        return tone_map(np.zeros((height, width, 3)), result.display_scale)
    corner_values = result.vertex_radiosity[result.patches.corners].astype(np.float32)
    dev = rs.device
    values = [wp.array(np.ascontiguousarray(corner_values[:, c]), dtype=wp.vec3, device=dev) for c in range(3)]
    # A cluster is painted from its source points on the source triangle a pixel's ray meets.
    sides = [result.point_radiosity] if result.side_values is None else list(result.side_values[1])
    point_values = np.concatenate(sides) if result.patches.clusters is not None else np.zeros((1, 3))
    values.append(wp.array(point_values.astype(np.float32), dtype=wp.vec3, device=dev))
    image = wp.zeros((height, width), dtype=wp.vec3, device=dev)
    sky_direction = wp.zeros((height, width), dtype=wp.vec3, device=dev)  # zero where a surface is seen
    distance_to_scene = float(np.linalg.norm(camera.position - rs.centre))
    wp.launch(
        render_radiosity,
        dim=(height, width),
        inputs=[
            rs.geometry,
            *values,
            len(scene.points) if result.side_values is not None else 0,
            wp.vec3(*(camera.position - rs.centre)),
            wp.vec3(*camera.forward),
            wp.vec3(*camera.right),
            wp.vec3(*camera.up),
            camera.tan_half_width,
            camera.tan_half_height,
            distance_to_scene + 2.0 * rs.diagonal,
            rs.ray_offset,
        ],
        outputs=[image, sky_direction],
        device=dev,
    )
    linear = image.numpy()
    if scene.dome_radiance is not None or scene.textured_domes:
        directions = sky_direction.numpy().astype(np.float64)
        sky = np.any(directions != 0.0, axis=2)
        linear[sky] = radiance_towards(scene.dome_radiance, scene.textured_domes, directions[sky])
    return tone_map(linear, result.display_scale)


def tone_map(linear, scale) -> np.ndarray:
    v = np.clip(linear * scale, 0.0, 1.0)
    srgb = np.where(v <= 0.0031308, 12.92 * v, 1.055 * np.power(v, 1.0 / 2.4) - 0.055)
    return np.round(srgb * 255.0).astype(np.uint8)
