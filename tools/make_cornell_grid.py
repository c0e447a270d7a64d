"""Write usd_scenes/cornell_grid.usda: the measured Cornell box with its walls cut into grids of faces.

Usage: python tools/make_cornell_grid.py [../shared/data/cornell_box.json] [usd_scenes/cornell_grid.usda] [N]

Same conventions as tools/make_cornell_box.py (whose helpers it uses): mm, Y up,
UsdPreviewSurface materials, one Mesh prim per wall / light / block with the
same names. Here each wall is an N x N grid (default 4) of quads obtained by
bilinear interpolation of the data's quad corners, so the grid follows the
measured, slightly skewed walls exactly. The ceiling is a grid whose cut lines
include the light's edges (each band split into about 1/N of the ceiling), minus
the light's cell, which the single-face Light fills exactly: no face overlaps
the light. The blocks keep their 5 faces each; the light is one face.

Every face winds counter-clockwise seen from its front (right-handed,
``orientation`` left at its default): walls face into the box, blocks out, the
light down. The script asserts it. The faces are the per-face reference cells
of tools/mitsuba_reference.py (benchmarks/data/cornell_grid_mitsuba.json).
"""

import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_cornell_box import WALLS, build_stage  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def bilinear(quad, u, v):
    """The point at (u, v) in [0, 1]^2 of the bilinear patch q0 -> q1 (u), q0 -> q3 (v)."""
    q = np.asarray(quad, dtype=float)
    return (1 - u) * (1 - v) * q[0] + u * (1 - v) * q[1] + u * v * q[2] + (1 - u) * v * q[3]


def grid(quad, us, vs, skip=()):
    """Quads of the bilinear patch between consecutive u and v cut values, wound like ``quad``."""
    quads = []
    for j in range(len(vs) - 1):
        for i in range(len(us) - 1):
            if (i, j) in skip:
                continue
            quads.append(
                [
                    bilinear(quad, us[i], vs[j]),
                    bilinear(quad, us[i + 1], vs[j]),
                    bilinear(quad, us[i + 1], vs[j + 1]),
                    bilinear(quad, us[i], vs[j + 1]),
                ]
            )
    return quads


def rectangle_coordinates(quad, point):
    """(u, v) of a point in the plane of a rectangular quad (q0 origin, q1 - q0 along u, q3 - q0 along v)."""
    q = np.asarray(quad, dtype=float)
    eu, ev = q[1] - q[0], q[3] - q[0]
    d = np.asarray(point, dtype=float) - q[0]
    return float(d @ eu / (eu @ eu)), float(d @ ev / (ev @ ev))


def cuts_through(inner, n):
    """Cut values on [0, 1] including the two ``inner`` values, each band split into ceil(width * n) pieces."""
    edges = [0.0, *sorted(inner), 1.0]
    cuts = [0.0]
    for a, b in zip(edges[:-1], edges[1:]):
        k = max(1, math.ceil((b - a) * n - 1e-9))
        cuts += [a + (b - a) * (i + 1) / k for i in range(k)]
    return cuts


def ceiling_grid(ceiling, light, n):
    """The ceiling cut along the light's edges (and between them), minus the light's cell."""
    q = np.asarray(ceiling, dtype=float)
    eu, ev = q[1] - q[0], q[3] - q[0]
    assert abs(eu @ ev) < 1e-9 * (eu @ eu) and np.allclose(q[0] + eu + ev, q[2]), "the ceiling must be a rectangle"
    uv = [rectangle_coordinates(q, p) for p in light]
    us, vs = sorted({round(u, 12) for u, _ in uv}), sorted({round(v, 12) for _, v in uv})
    assert len(us) == 2 and len(vs) == 2, "the light must be a rectangle aligned with the ceiling"
    ucuts, vcuts = cuts_through(us, n), cuts_through(vs, n)
    hole = (ucuts.index(us[0]), vcuts.index(vs[0]))
    assert ucuts[hole[0] + 1] == us[1] and vcuts[hole[1] + 1] == vs[1], "the light must be one cell"
    quads = grid(q, ucuts, vcuts, skip={hole})
    cell = grid(q, ucuts[hole[0] : hole[0] + 2], vcuts[hole[1] : hole[1] + 2])[0]
    for corner in cell:  # the hole is exactly the light
        assert min(np.linalg.norm(corner - np.asarray(p, float)) for p in light) < 1e-6
    return quads


def main(data_path, out_path, n=4):
    data = json.loads(Path(data_path).read_text())
    steps = np.linspace(0.0, 1.0, n + 1)

    def wall_quads(prim, data):
        return (
            ceiling_grid(data["ceiling"], data["light"], n)
            if prim == "Ceiling"
            else grid(data[WALLS[prim]], steps, steps)
        )

    doc = (
        "Cornell box from the Cornell Program of Computer Graphics' measured data (mm, Y up), walls cut into "
        f"{n} x {n} grids of faces (the ceiling along the light's edges), written by tools/make_cornell_grid.py"
    )
    Path(out_path).write_text(build_stage(data, wall_quads, doc))
    print(f"wrote {out_path}")


if __name__ == "__main__":
    main(
        sys.argv[1] if len(sys.argv) > 1 else ROOT.parent / "shared" / "data" / "cornell_box.json",
        sys.argv[2] if len(sys.argv) > 2 else ROOT / "usd_scenes" / "cornell_grid.usda",
        int(sys.argv[3]) if len(sys.argv) > 3 else 4,
    )
