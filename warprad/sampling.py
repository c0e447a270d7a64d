"""What the ray kernels share for sampling: the low-discrepancy sequence, points and
directions drawn from it, and the multiple-importance-sampling weights of direct light.

The sequence is a Kronecker (R4) sequence in 32-bit fixed point, rotated per patch
by random offsets drawn from the seed and the patch's key, so each patch's stream is
deterministic and independent of mesh order. Used by warprad.formfactors (cosine
rays), warprad.direct (emitter samples) and warprad.sky (sun rays).
"""

import warp as wp

# Generalised golden ratio for 4-D (root of x^5 = x + 1), as 32-bit fixed-point steps.
_PHI4 = 1.1673039782614187
KRONECKER_STEPS = tuple(int((1.0 / _PHI4 ** (d + 1)) % 1.0 * 2**32) for d in range(4))
STEP_1, STEP_2, STEP_3, STEP_4 = (wp.constant(wp.uint32(step)) for step in KRONECKER_STEPS)


@wp.func
def kronecker(rotation: wp.uint32, step: wp.uint32, index: wp.uint32) -> float:
    x = rotation + step * index  # wraps modulo 2^32: the fractional part
    return float(x >> wp.uint32(8)) * (1.0 / 16777216.0)


@wp.func
def sequence_rotation(seed: int, key: int):
    """The four random 32-bit rotations of a patch's low-discrepancy sequence."""
    state = wp.rand_init(seed, key)
    r1 = wp.uint32(wp.randi(state))
    r2 = wp.uint32(wp.randi(state))
    r3 = wp.uint32(wp.randi(state))
    r4 = wp.uint32(wp.randi(state))
    return r1, r2, r3, r4


@wp.func
def point_on_triangle(a: wp.vec3, b: wp.vec3, c: wp.vec3, u: float, v: float) -> wp.vec3:
    """Uniform over the triangle for (u, v) uniform over the unit square."""
    s = wp.sqrt(u)
    return a * (1.0 - s) + b * (s * (1.0 - v)) + c * (s * v)


@wp.func
def cosine_direction(u: float, v: float, n: wp.vec3, t: wp.vec3, b: wp.vec3) -> wp.vec3:
    # Shirley-Chiu concentric square-to-disk map keeps the strata's shape.
    a = 2.0 * u - 1.0
    c = 2.0 * v - 1.0
    r = float(0.0)
    phi = float(0.0)
    if wp.abs(a) > wp.abs(c):
        r = a
        phi = (wp.pi / 4.0) * (c / a)
    elif c != 0.0:
        r = c
        phi = wp.pi / 2.0 - (wp.pi / 4.0) * (a / c)
    x = r * wp.cos(phi)
    y = r * wp.sin(phi)
    z = wp.sqrt(wp.max(0.0, 1.0 - x * x - y * y))
    return wp.normalize(x * t + y * b + z * n)


@wp.struct
class SampledEmitters:
    """How warprad.direct samples small emitters, for the MIS weights of both strategies."""

    area_pdf: wp.array(dtype=float)  # per patch: P(pick patch) / area (1/stage unit^2); 0 if not sampled
    emission: wp.array(dtype=wp.vec3)  # per patch E (radiance, linear RGB)
    light_samples: float  # emitter samples per patch (n_l); 0 when nothing is sampled
    hemisphere_rays: float  # cosine rays per patch (n_h)


@wp.func
def mis_direct(em: SampledEmitters, j: int, cos_i: float, cos_j: float, r2: float, from_emitter: bool) -> wp.vec3:
    """One sample's power-heuristic (beta = 2) contribution to D_i = sum_j F_ij E_j.

    With a = n_h cos_i/pi (cosine rays, pdf per solid angle) and b = n_l area_pdf_j
    r^2 / cos_j (emitter samples), a sample contributes E_j (cos_i/pi) own / (a^2 + b^2),
    own being a or b for the strategy that drew it. Both are bounded by E_j / n_h,
    so near pairs (1/r^2) need no near/far split; scaled here by (pi cos_j)^2.
    """
    a = em.hemisphere_rays * cos_i * cos_j
    b = em.light_samples * wp.pi * em.area_pdf[j] * r2
    own = a
    if from_emitter:
        own = b
    return em.emission[j] * (cos_i * cos_j * own / (a * a + b * b))


def no_sampled_emitters(device) -> SampledEmitters:
    em = SampledEmitters()
    em.area_pdf = wp.zeros(1, dtype=float, device=device)
    em.emission = wp.zeros(1, dtype=wp.vec3, device=device)
    em.light_samples, em.hemisphere_rays = 0.0, 1.0
    return em
