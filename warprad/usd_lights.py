"""UsdLux lights as warprad emitters.

Honoured, per the UsdLux schema (radiance L = intensity x 2^exposure x color
x blackbody(colorTemperature) when enableColorTemperature, x inputs:diffuse):

- ``RectLight`` (width x height) and ``DiskLight`` (radius, a 32-gon) emit from
  their local -Z side; ``SphereLight`` (radius, an icosphere) and
  ``CylinderLight`` (length along X, radius; its side, a 32-sided prism) emit
  outwards. Each polygon mesh is scaled to its shape's area (pi r^2, 4 pi r^2,
  2 pi r length), so an unnormalized light emits the shape's power. With
  ``normalize`` their radiance is divided by their world-space area. They
  become black (rho = 0), one-sided emitter patches: they block light behind them.
- ``DomeLight`` and ``DomeLight_1``: untextured, a uniform sky of radiance L
  all around, which patches see through the rays of theirs that escape the
  scene; with a lat-long ``inputs:texture:file``, L x the texture, oriented
  and sampled as warprad.dome says.
- ``DistantLight``: a sun along its local -Z with angular diameter ``angle``;
  its irradiance on a surface facing it is L x the sun's solid angle, or
  intensity x 2^exposure x color directly when ``normalize`` is on. Patches see
  it through shadow rays.

Refused (warprad.usd_in turns the ValueError of :func:`check_light_inputs` into an error
naming the stage and the prim): a NaN or infinite ``intensity``, ``exposure``, ``diffuse``,
``color``, ``colorTemperature``, ``angle`` or size; a negative intensity, diffuse, colour
channel or size; a colour temperature <= 0; an ``angle`` outside [0, 180] degrees.
A negative ``exposure`` is a dimmer light (2^exposure), not an error. The reader also
refuses a resulting radiance that is not finite or exceeds what float32 outputs can hold.

Light linking (``collection:lightLink``, ``collection:shadowLink``) is not
honoured: radiosity carries every emitter's light to every surface (a patch lit
by a light re-emits it to all). A light whose collections leave out any baked
mesh gets one warning naming the light and what it excludes.

Ignored, with a warning when authored: textures of lights other than domes,
shaping (cone, focus, IES), ``treatAsPoint``/``treatAsLine``, shadow controls,
light filters and ``inputs:specular`` (radiosity is diffuse only).
"""

import math
from dataclasses import dataclass

import numpy as np
import trimesh
from pxr import Usd, UsdLux

AREA_LIGHTS = (UsdLux.RectLight, UsdLux.DiskLight, UsdLux.SphereLight, UsdLux.CylinderLight)
IGNORED_PREFIXES = ("inputs:texture:", "inputs:shaping:", "shaping:", "inputs:shadow:", "shadow:", "light:filters")
IGNORED_NAMES = ("treatAsPoint", "treatAsLine", "inputs:specular")
DISK_SIDES = 32
# pi r^2 over the inscribed DISK_SIDES-gon's area, and 2 pi r over its perimeter.
POLYGON_TO_CIRCLE_AREA = math.pi / (0.5 * DISK_SIDES * math.sin(2.0 * math.pi / DISK_SIDES))
POLYGON_TO_CIRCLE_PERIMETER = math.pi / (DISK_SIDES * math.sin(math.pi / DISK_SIDES))


@dataclass
class DistantLight:
    to_light: np.ndarray  # (3,) unit vector from the scene towards the sun
    irradiance: np.ndarray  # (3,) on a surface facing the sun, radiance x steradian
    cos_half_angle: float
    prim_path: str


def is_light(prim: Usd.Prim) -> bool:
    lights = AREA_LIGHTS + (UsdLux.DomeLight, UsdLux.DomeLight_1, UsdLux.DistantLight)
    return prim.HasAPI(UsdLux.LightAPI) or any(prim.IsA(t) for t in lights)


def check_light_inputs(prim: Usd.Prim, time_code):
    """Raise ValueError naming the first authored input no light can have (see the module docstring)."""
    light = UsdLux.LightAPI(prim)
    checks = [
        (light.GetIntensityAttr(), 0.0, math.inf),
        (light.GetExposureAttr(), -math.inf, math.inf),
        (light.GetDiffuseAttr(), 0.0, math.inf),
        (light.GetColorAttr(), 0.0, math.inf),
    ]
    if _get(light.GetEnableColorTemperatureAttr(), time_code, False):
        checks.append((light.GetColorTemperatureAttr(), math.ulp(0.0), math.inf))
    if prim.IsA(UsdLux.DistantLight):
        checks.append((UsdLux.DistantLight(prim).GetAngleAttr(), 0.0, 180.0))
    for schema, names in (
        (UsdLux.RectLight, ("Width", "Height")),
        (UsdLux.DiskLight, ("Radius",)),
        (UsdLux.SphereLight, ("Radius",)),
        (UsdLux.CylinderLight, ("Radius", "Length")),
    ):
        if prim.IsA(schema):
            checks += [(getattr(schema(prim), f"Get{name}Attr")(), 0.0, math.inf) for name in names]
    for attr, lowest, highest in checks:
        value = _get(attr, time_code, None)
        if value is None:
            continue
        values = np.asarray(value, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(values)):
            raise ValueError(f"{attr.GetName()} must be finite (it is {_show(value)})")
        if np.any(values < lowest) or np.any(values > highest):
            if math.isfinite(highest):
                bound = f"within [{lowest:g}, {highest:g}]"
            else:
                bound = ">= 0" if lowest == 0 else "> 0"
            raise ValueError(f"{attr.GetName()} must be {bound} (it is {_show(value)})")


def _get(attr, time_code, default):
    return attr.Get(time_code) if attr and attr.HasValue() else default


def _show(value) -> str:
    return f"{value:g}" if isinstance(value, (int, float)) else "(" + ", ".join(f"{v:g}" for v in value) + ")"


def light_radiance(prim: Usd.Prim, time_code) -> np.ndarray:
    """RGB radiance of the light's inputs (float64; inf or NaN where exposure overflows, for the caller to refuse)."""
    light = UsdLux.LightAPI(prim)
    get = lambda attr, default: attr.Get(time_code) if attr and attr.HasValue() else default  # noqa: E731
    exposure = get(light.GetExposureAttr(), 0.0)
    radiance = get(light.GetIntensityAttr(), 1.0) * (2.0**exposure if exposure < 1024 else math.inf)
    radiance *= get(light.GetDiffuseAttr(), 1.0)
    with np.errstate(over="ignore", invalid="ignore"):
        rgb = np.asarray(get(light.GetColorAttr(), (1.0, 1.0, 1.0)), dtype=np.float64) * radiance
    if get(light.GetEnableColorTemperatureAttr(), False):
        rgb = rgb * np.asarray(UsdLux.BlackbodyTemperatureAsRgb(get(light.GetColorTemperatureAttr(), 6500.0)))
    return rgb


def ignored_attributes(prim: Usd.Prim) -> list[str]:
    names = [a.GetName() for a in prim.GetAuthoredAttributes()] + [r.GetName() for r in prim.GetAuthoredRelationships()]
    return [n for n in names if n.startswith(IGNORED_PREFIXES) or n in IGNORED_NAMES]


def light_link_warnings(lights, mesh_paths) -> list[str]:
    """One warning per light whose lightLink or shadowLink collection excludes any of ``mesh_paths``."""
    warnings = []
    for prim in lights:
        light = UsdLux.LightAPI(prim)
        excluding = []
        for what, collection in (
            ("lightLink", light.GetLightLinkCollectionAPI()),
            ("shadowLink", light.GetShadowLinkCollectionAPI()),
        ):
            query = collection.ComputeMembershipQuery()
            excluded = [p for p in mesh_paths if not query.IsPathIncluded(p)]
            if excluded:
                more = f" and {len(excluded) - 1} more" if len(excluded) > 1 else ""
                excluding.append(f"collection:{what} excludes {excluded[0]}{more}")
        if excluding:
            warnings.append(
                f"{prim.GetPath()}: light linking is not honoured: {'; '.join(excluding)}; "
                "radiosity lights and shadows them all"
            )
    return warnings


def area_light_polygons(prim: Usd.Prim, time_code):
    """Local-space (points, faceVertexCounts, faceVertexIndices) of an area light, fronts emitting."""
    get = lambda attr, default: attr.Get(time_code) if attr and attr.HasValue() else default  # noqa: E731
    if prim.IsA(UsdLux.RectLight):
        rect = UsdLux.RectLight(prim)
        w, h = 0.5 * get(rect.GetWidthAttr(), 1.0), 0.5 * get(rect.GetHeightAttr(), 1.0)
        points = np.array([(-w, -h, 0), (-w, h, 0), (w, h, 0), (w, -h, 0)], dtype=np.float64)  # normal -Z
        return points, np.array([4]), np.arange(4)
    if prim.IsA(UsdLux.DiskLight):
        # The polygon's radius is the disk's scaled to the disk's area (pi r^2): the inscribed
        # polygon's falls short of it, and with it the power an unnormalized light emits.
        r = get(UsdLux.DiskLight(prim).GetRadiusAttr(), 0.5) * POLYGON_TO_CIRCLE_AREA**0.5
        a = -np.linspace(0.0, 2.0 * math.pi, DISK_SIDES, endpoint=False)  # clockwise seen from +Z: normal -Z
        return (
            np.stack([r * np.cos(a), r * np.sin(a), np.zeros_like(a)], axis=1),
            np.array([DISK_SIDES]),
            np.arange(DISK_SIDES),
        )
    if prim.IsA(UsdLux.SphereLight):
        radius = get(UsdLux.SphereLight(prim).GetRadiusAttr(), 0.5)
        sphere = trimesh.creation.icosphere(subdivisions=2, radius=radius)
        # Scaled to the sphere's area: the inscribed icosphere's falls short of it, and with it
        # the power an unnormalized light emits and its mean projected area (Cauchy).
        sphere.apply_scale(math.sqrt(4.0 * math.pi * radius * radius / sphere.area))
        return sphere.vertices, np.full(len(sphere.faces), 3), sphere.faces.reshape(-1)
    cyl = UsdLux.CylinderLight(prim)
    r, length = get(cyl.GetRadiusAttr(), 0.5), get(cyl.GetLengthAttr(), 1.0)
    # The prism's radius makes its side's area the cylinder's (2 pi r length), as for the disk.
    tube = trimesh.creation.cylinder(radius=r * POLYGON_TO_CIRCLE_PERIMETER, height=length, sections=DISK_SIDES)
    tube.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, [0, 1, 0]))  # axis Z -> X
    side = np.abs(tube.face_normals[:, 0]) < 0.5  # the caps do not emit in UsdLux
    return tube.vertices, np.full(int(side.sum()), 3), tube.faces[side].reshape(-1)


def polygon_area(points_world, counts, indices) -> float:
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    total = 0.0
    for start, count in zip(starts, counts):
        p = points_world[indices[start : start + count]]
        total += 0.5 * np.linalg.norm(np.cross(p[1:-1] - p[0], p[2:] - p[0]).sum(axis=0))
    return total


def normalize_enabled(prim: Usd.Prim, time_code) -> bool:
    attr = UsdLux.LightAPI(prim).GetNormalizeAttr()
    return bool(attr.Get(time_code)) if attr and attr.HasValue() else False


def distant_light(prim: Usd.Prim, world: np.ndarray, time_code) -> DistantLight:
    attr = UsdLux.DistantLight(prim).GetAngleAttr()
    angle_deg = attr.Get(time_code) if attr and attr.HasValue() else 0.53
    half = math.radians(max(angle_deg, 1e-4)) / 2.0
    radiance = light_radiance(prim, time_code)
    solid_angle = 2.0 * math.pi * (1.0 - math.cos(half))
    irradiance = radiance if normalize_enabled(prim, time_code) else radiance * solid_angle
    to_light = world[2, :3] / np.linalg.norm(world[2, :3])  # light travels along local -Z
    return DistantLight(to_light, irradiance, math.cos(half), str(prim.GetPath()))
