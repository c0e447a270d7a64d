"""Small stages authored from Python: grids, boxes and meshes with materials.

Used by the tests, the benchmark and the examples. Positions are in stage
units; faces wind counter-clockwise seen from their front.
"""

from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade


def grid_quads(origin, u, v, nu, nv):
    """nu x nv quads spanning origin + [0,1]u + [0,1]v, counter-clockwise around u x v."""
    o, u, v = (np.asarray(x, dtype=float) for x in (origin, u, v))
    return [
        [
            o + u * i / nu + v * j / nv,
            o + u * (i + 1) / nu + v * j / nv,
            o + u * (i + 1) / nu + v * (j + 1) / nv,
            o + u * i / nu + v * (j + 1) / nv,
        ]
        for j in range(nv)
        for i in range(nu)
    ]


def box_faces(size=1.0, inward=True, n=1):
    """The six walls of the cube [0, size]^3, each an n x n grid of quads facing in (or out)."""
    s = float(size)
    walls = [
        ((0, 0, 0), (s, 0, 0), (0, s, 0)),
        ((0, 0, s), (s, 0, 0), (0, s, 0)),
        ((0, 0, 0), (s, 0, 0), (0, 0, s)),
        ((0, s, 0), (s, 0, 0), (0, 0, s)),
        ((0, 0, 0), (0, s, 0), (0, 0, s)),
        ((s, 0, 0), (0, s, 0), (0, 0, s)),
    ]
    centre = np.full(3, s / 2)
    faces = []
    for origin, u, v in walls:
        quads = grid_quads(origin, u, v, n, n)
        into = np.dot(np.cross(u, v), centre - np.asarray(origin, float)) > 0
        faces.append([q if into == inward else q[::-1] for q in quads])
    return faces


def block_on_floor(corner, size):
    """The five outward quads of a cube of side ``size`` whose lowest corner is ``corner``, standing on the plane
    y = corner's y: no bottom face (it would lie on the floor)."""
    x0, y0, z0 = map(float, corner)
    quads = [[(x0 + size * x, y0 + size * y, z0 + size * z) for x, y, z in q] for w in box_faces(1.0, False) for q in w]
    return [q for q in quads if not all(abs(p[1] - y0) < 1e-12 for p in q)]


def uv_sphere(n_lon: int, n_lat: int, radius=1.0, inward=True):
    """Faces of a UV sphere inscribed in the given radius, ring by ring from +y (triangles at the poles)."""

    def point(i, j):
        theta, phi = np.pi * j / n_lat, 2 * np.pi * i / n_lon
        return radius * np.array([np.sin(theta) * np.cos(phi), np.cos(theta), np.sin(theta) * np.sin(phi)])

    faces = []
    for j in range(n_lat):
        for i in range(n_lon):
            quad = [
                point(i, j),
                point(i, j + 1),
                point(i + 1, j + 1),
                point(i + 1, j),
            ]  # counter-clockwise seen from inside
            face = quad[1:] if j == 0 else quad[:2] + quad[3:] if j == n_lat - 1 else quad
            faces.append(face if inward else face[::-1])
    return faces


def sphere_light_stage(path, n_lon: int, n_lat: int, emitting_rings: int, rho=0.5):
    """A UV sphere seen from inside whose first rings (from +y) emit E = 1 with rho = 0,
    the rest ("/World/Rest") reflecting ``rho``: (stage path, radiosity every Rest face should read).

    In a sphere F_ij = A_j / A for every pair, so every point receives the same
    irradiance H = P / A, where the total power P = P_E / (1 - <rho>_area)
    follows from the energy balance: every receiving face reads rho P_E / (A (1 - <rho>)).
    Areas are the polygons' (the inscribed polyhedron's), not the sphere's.
    """
    faces = uv_sphere(n_lon, n_lat)
    split = n_lon * emitting_rings
    area = np.array(
        [0.5 * np.linalg.norm(sum(np.cross(f[k], f[(k + 1) % len(f)]) for k in range(len(f)))) for f in faces]
    )
    stage = author_stage(
        path,
        [
            {"name": "Light", "faces": faces[:split], "diffuse": (0, 0, 0), "emissive": (1, 1, 1)},
            {"name": "Rest", "faces": faces[split:], "diffuse": (rho,) * 3},
        ],
    )
    mean_rho = rho * area[split:].sum() / area.sum()
    return stage, rho * area[:split].sum() / (area.sum() * (1 - mean_rho))


def furnace_stage(path, rho: float):
    """The closed unit box facing in, every wall emitting E = 1 with reflectance rho: B = E / (1 - rho) everywhere."""
    return author_stage(
        path,
        [{"name": "Box", "faces": [q for w in box_faces() for q in w], "diffuse": (rho,) * 3, "emissive": (1, 1, 1)}],
    )


def glowing_wall_stage(path, rho: float, n: int = 1):
    """The closed unit box facing in (n x n quads per wall), reflectance rho everywhere; wall 0 ("/World/Light")
    emits E = 1.

    Power balance: sum A B = sum A E / (1 - rho) = 1 / (1 - rho).
    """
    walls = box_faces(n=n)
    return author_stage(
        path,
        [
            {"name": "Box", "faces": [q for w in walls[1:] for q in w], "diffuse": (rho,) * 3},
            {"name": "Light", "faces": walls[0], "diffuse": (rho,) * 3, "emissive": (1, 1, 1)},
        ],
    )


def near_small_emitter_cases(size: float = 0.2) -> dict:
    """name -> (receiver, emitter, (a, b, c) of the analytic factor): a ``size`` square receiver (z = 0, facing +z)
    with a ``size`` square emitter close by, for small_emitter_stage.

    "quarter-size gap": the emitter parallel above it at a quarter of its size, F = parallel_rectangles_ff(a, b, c);
    "touching": the emitter standing on its edge x = 0, facing +x, F = perpendicular_rectangles_ff(a, b, c).
    """
    s, h = float(size), 0.25 * float(size)
    receiver = [(0, 0, 0), (s, 0, 0), (s, s, 0), (0, s, 0)]
    return {
        "quarter-size gap": (receiver, [(0, 0, h), (0, s, h), (s, s, h), (s, 0, h)], (s, s, h)),
        "touching": (receiver, [(0, 0, 0), (0, s, 0), (0, s, s), (0, 0, s)], (s, s, s)),
    }


def small_emitter_stage(path, receiver, emitter, floor_half_width: float = 0.6):
    """Receiver (rho = 0.5) and emitter (E = 1, rho = 0) polygons over a black floor (rho = 0, just below z = 0,
    facing +z) that makes the emitter small next to the scene (warprad.direct samples it): B_receiver = 0.5 F."""
    w = float(floor_half_width)
    floor = [(-w, -w, -0.001), (w, -w, -0.001), (w, w, -0.001), (-w, w, -0.001)]
    return author_stage(
        path,
        [
            {"name": "Receiver", "faces": [receiver], "diffuse": (0.5,) * 3},
            {"name": "Light", "faces": [emitter], "diffuse": (0, 0, 0), "emissive": (1, 1, 1)},
            {"name": "Floor", "faces": [floor], "diffuse": (0.0,) * 3},
        ],
    )


def author_stage(path, meshes, meters_per_unit=1.0, up_axis="Y"):
    """Write a stage of meshes: dicts with name, faces, and optional diffuse,
    emissive, display_color, orientation, translate, scale, and shared_points (True: faces share the points
    at equal positions; by default each face has points of its own, as a triangle soup)."""
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
    UsdGeom.SetStageUpAxis(stage, up_axis)
    root = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(root.GetPrim())
    for m in meshes:
        points, counts, indices, index_of = [], [], [], {}
        for face in m["faces"]:
            counts.append(len(face))
            for p in face:
                point = Gf.Vec3f(*map(float, p))
                key = tuple(point) if m.get("shared_points") else len(points)
                if key not in index_of:
                    index_of[key] = len(points)
                    points.append(point)
                indices.append(index_of[key])
        mesh = UsdGeom.Mesh.Define(stage, f"/World/{m['name']}")
        mesh.CreatePointsAttr(points)
        mesh.CreateFaceVertexCountsAttr(counts)
        mesh.CreateFaceVertexIndicesAttr(indices)
        if "orientation" in m:
            mesh.CreateOrientationAttr(m["orientation"])
        if "translate" in m:
            mesh.AddTranslateOp().Set(Gf.Vec3d(*m["translate"]))
        if "scale" in m:
            mesh.AddScaleOp().Set(Gf.Vec3f(*m["scale"]))
        if "display_color" in m:
            mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set([Gf.Vec3f(*m["display_color"])])
        if "diffuse" in m or "emissive" in m:
            material = UsdShade.Material.Define(stage, f"/World/Looks/{m['name']}")
            shader = UsdShade.Shader.Define(stage, f"/World/Looks/{m['name']}/Surface")
            shader.CreateIdAttr("UsdPreviewSurface")
            if "diffuse" in m:
                shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*m["diffuse"]))
            if "emissive" in m:
                shader.CreateInput("emissiveColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*m["emissive"]))
            material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
            UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)
    stage.GetRootLayer().Save()
    return Path(path)
