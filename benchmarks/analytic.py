"""Analytic configuration (form) factors from Howell's catalogue, for tests and benchmarks.

All factors are dimensionless fractions of the power leaving the first surface.
"""

import math


def parallel_rectangles_ff(a, b, c):
    """Howell: directly opposed a x b rectangles at distance c."""
    x, y = a / c, b / c
    return (
        2
        / (math.pi * x * y)
        * (
            math.log(math.sqrt((1 + x * x) * (1 + y * y) / (1 + x * x + y * y)))
            + x * math.sqrt(1 + y * y) * math.atan(x / math.sqrt(1 + y * y))
            + y * math.sqrt(1 + x * x) * math.atan(y / math.sqrt(1 + x * x))
            - x * math.atan(x)
            - y * math.atan(y)
        )
    )


def perpendicular_rectangles_ff(edge, w, h):
    """Howell: from A1 (width w) to A2 (width h), perpendicular, sharing an edge of length edge."""
    H, W = h / edge, w / edge
    a = (1 + W * W) * (1 + H * H) / (1 + W * W + H * H)
    b = (W * W * (1 + W * W + H * H) / ((1 + W * W) * (W * W + H * H))) ** (W * W)
    c = (H * H * (1 + W * W + H * H) / ((1 + H * H) * (W * W + H * H))) ** (H * H)
    return (1 / (math.pi * W)) * (
        W * math.atan(1 / W)
        + H * math.atan(1 / H)
        - math.sqrt(H * H + W * W) * math.atan(1 / math.sqrt(H * H + W * W))
        + 0.25 * math.log(a * b * c)
    )


def coaxial_disks_ff(r1, r2, h):
    """Howell: coaxial parallel disks of radii r1 (emitting) and r2 at distance h."""
    R1, R2 = r1 / h, r2 / h
    x = 1 + (1 + R2 * R2) / (R1 * R1)
    return (x - math.sqrt(x * x - 4 * (R2 / R1) ** 2)) / 2
