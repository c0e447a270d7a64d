"""What the ray kernels share for sampling: the sample sequences, points and
directions drawn from them, and the multiple-importance-sampling weights of direct light.

Every ray kernel draws a 4-D sample per ray: (u1, u2) places the ray's origin on
its patch, (u3, u4) picks its direction (or emitter point, or sun-disk point).
``patch_sample`` gives it from one of ``SAMPLERS``:

- "sobol" (default): padded, Owen-scrambled Sobol (0, 2)-sequences, as in PBRT-v4's
  PaddedSobolSampler. Each pair is the first two Sobol dimensions, which are
  stratified in every elementary interval for a power-of-two count; the origin
  pair's index is shuffled by a per-patch permutation so the two pairs are not
  correlated. Inside a sphere half of whose faces emit, it lowered the face error
  of 512-ray rows by 1.2-1.35x against "kronecker" (the same rays otherwise).
- "kronecker": a Kronecker (R4) sequence in 32-bit fixed point, randomly rotated.
- "random": independent uniform numbers, for comparison.

Scrambling seeds come from the bake's seed and the patch's key, so each patch's
stream is deterministic and independent of mesh order. Used by
warprad.formfactors (cosine rays), warprad.direct (emitter samples) and
warprad.sky (sun rays) and warprad.dome (textured sky rays).
"""

import warp as wp

from .settings import SAMPLERS

# The kernels take a sampler as its position in SAMPLERS.
SAMPLER_SOBOL, SAMPLER_KRONECKER, SAMPLER_RANDOM = (SAMPLERS.index(name) for name in ("sobol", "kronecker", "random"))
# Seed offsets that give each ray kernel a sample stream of its own (primes, far apart), so that
# the emitter and sun samples of a patch are not correlated with its form-factor rays (offset 0).
DIRECT_LIGHT_STREAM = 104729
SUN_STREAM = 7919
DOME_COSINE_STREAM = 15485863  # warprad.dome's cosine rays
DOME_MAP_STREAM = 32452843  # and its rays drawn from the map

# Generalised golden ratio for 4-D (root of x^5 = x + 1), as 32-bit fixed-point steps.
_PHI4 = 1.1673039782614187
KRONECKER_STEPS = tuple(int((1.0 / _PHI4 ** (d + 1)) % 1.0 * 2**32) for d in range(4))
STEP_1, STEP_2, STEP_3, STEP_4 = (wp.constant(wp.uint32(step)) for step in KRONECKER_STEPS)
# Multipliers of the hash-based Owen scrambling (Burley 2020) and of the index permutation (Kensler 2013).
OWEN_1, OWEN_2, OWEN_3 = (wp.constant(wp.uint32(m)) for m in (0x3D20ADEA, 0x05526C56, 0x53A22864))
SHUFFLE_1, SHUFFLE_2, SHUFFLE_3, SHUFFLE_4 = (
    wp.constant(wp.uint32(m)) for m in (0xE170893D, 0x0929EB3F, 0x6935FA69, 0x74DCB303)
)
TO_UNIT = wp.constant(1.0 / 16777216.0)  # 24 bits: the float32 mantissa


@wp.func
def kronecker(rotation: wp.uint32, step: wp.uint32, index: wp.uint32) -> float:
    x = rotation + step * index  # wraps modulo 2^32: the fractional part
    return float(x >> wp.uint32(8)) * TO_UNIT


@wp.func
def sequence_rotation(seed: int, key: int):
    """The four random 32-bit scrambling seeds of a patch's sequence."""
    state = wp.rand_init(seed, key)
    r1 = wp.uint32(wp.randi(state))
    r2 = wp.uint32(wp.randi(state))
    r3 = wp.uint32(wp.randi(state))
    r4 = wp.uint32(wp.randi(state))
    return r1, r2, r3, r4


@wp.func
def patch_sample(sampler: int, seed: int, key: int, index: int, count: int) -> wp.vec4:
    """Sample ``index`` of ``count`` for one patch: (origin u1, u2; direction u3, u4) in [0, 1)^4.

    ``sampler`` is the position of a name in SAMPLERS; ``seed`` tells the kernels' streams apart.
    """
    r1, r2, r3, r4 = sequence_rotation(seed, key)
    return rotated_sample(sampler, r1, r2, r3, r4, seed ^ key, index, count)


@wp.func
def rotated_sample(
    sampler: int, r1: wp.uint32, r2: wp.uint32, r3: wp.uint32, r4: wp.uint32, stream: int, index: int, count: int
) -> wp.vec4:
    """``patch_sample`` with the patch's scrambling seeds (sequence_rotation) drawn once, for kernels that loop
    over samples."""
    if sampler == SAMPLER_RANDOM:
        state = wp.rand_init(stream, index)
        return wp.vec4(wp.randf(state), wp.randf(state), wp.randf(state), wp.randf(state))
    i = wp.uint32(index)
    if sampler == SAMPLER_KRONECKER:
        return wp.vec4(
            kronecker(r1, STEP_1, i), kronecker(r2, STEP_2, i), kronecker(r3, STEP_3, i), kronecker(r4, STEP_4, i)
        )
    origin = sobol_pair(shuffled_index(i, wp.uint32(count), r1), r2, r3)
    direction = sobol_pair(i, r4, r1 ^ r3)
    return wp.vec4(origin[0], origin[1], direction[0], direction[1])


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
    light_samples: float  # emitter samples per patch (n_l); 0 when nothing is sampled
    hemisphere_rays: float  # cosine rays per patch (n_h)


@wp.func
def mis_coefficient(em: SampledEmitters, j: int, cos_i: float, cos_j: float, r2: float, from_emitter: bool) -> float:
    """One sample's power-heuristic (beta = 2) contribution to D_i = sum_j F_ij E_j, per unit E_j.

    With a = n_h cos_i/pi (cosine rays, pdf per solid angle) and b = n_l area_pdf_j
    r^2 / cos_j (emitter samples), a sample contributes E_j (cos_i/pi) own / (a^2 + b^2),
    own being a or b for the strategy that drew it. Both are bounded by E_j / n_h,
    so near pairs (1/r^2) need no near/far split; scaled here by (pi cos_j)^2.
    Returned without E_j, so the estimate is linear in the emitters' radiance
    (warprad.direct multiplies it in; a relight re-weights it, warprad.transport_cache).
    """
    a = em.hemisphere_rays * cos_i * cos_j
    b = em.light_samples * wp.pi * em.area_pdf[j] * r2
    own = a
    if from_emitter:
        own = b
    return cos_i * cos_j * own / (a * a + b * b)


def no_sampled_emitters(device) -> SampledEmitters:
    em = SampledEmitters()
    em.area_pdf = wp.zeros(1, dtype=float, device=device)
    em.light_samples, em.hemisphere_rays = 0.0, 1.0
    return em


@wp.func
def reverse_bits(x: wp.uint32) -> wp.uint32:
    x = ((x >> wp.uint32(1)) & wp.uint32(0x55555555)) | ((x & wp.uint32(0x55555555)) << wp.uint32(1))
    x = ((x >> wp.uint32(2)) & wp.uint32(0x33333333)) | ((x & wp.uint32(0x33333333)) << wp.uint32(2))
    x = ((x >> wp.uint32(4)) & wp.uint32(0x0F0F0F0F)) | ((x & wp.uint32(0x0F0F0F0F)) << wp.uint32(4))
    x = ((x >> wp.uint32(8)) & wp.uint32(0x00FF00FF)) | ((x & wp.uint32(0x00FF00FF)) << wp.uint32(8))
    return (x >> wp.uint32(16)) | (x << wp.uint32(16))


@wp.func
def owen_hash(reversed_bits: wp.uint32, seed: wp.uint32) -> wp.uint32:
    """Nested uniform (Owen) scrambling of a base-2 fraction, given and returned bit-reversed.

    A hash whose bits each depend only on the bits below them (Laine & Karras 2011,
    with Burley's 2020 constants) is, on the reversed fraction, a scramble whose
    every digit depends only on the digits before it: the nesting Owen's needs.
    """
    x = reversed_bits ^ (reversed_bits * OWEN_1)
    x = x + seed
    x = x * ((seed >> wp.uint32(16)) | wp.uint32(1))
    x = x ^ (x * OWEN_2)
    return x ^ (x * OWEN_3)


@wp.func
def sobol_pair(index: wp.uint32, seed_u: wp.uint32, seed_v: wp.uint32) -> wp.vec2:
    """Point ``index`` of the first two Sobol dimensions, each Owen-scrambled: a (0, 2)-sequence.

    Both dimensions are built bit-reversed, which is what the scrambling hash
    takes: dimension 0 (van der Corput) reversed is the index itself, and
    dimension 1 (generator matrix: Pascal's triangle mod 2) reversed has the
    columns c_0 = 1, c_(k+1) = c_k ^ (c_k << 1).
    """
    v = wp.uint32(0)
    column = wp.uint32(1)
    i = index
    while i != wp.uint32(0):
        if (i & wp.uint32(1)) != wp.uint32(0):
            v = v ^ column
        i = i >> wp.uint32(1)
        column = column ^ (column << wp.uint32(1))
    u = reverse_bits(owen_hash(index, seed_u))
    v = reverse_bits(owen_hash(v, seed_v))
    return wp.vec2(float(u >> wp.uint32(8)) * TO_UNIT, float(v >> wp.uint32(8)) * TO_UNIT)


@wp.func
def shuffled_index(index: wp.uint32, count: wp.uint32, seed: wp.uint32) -> wp.uint32:
    """A pseudo-random permutation of [0, count): a bijective hash on the next power
    of two's bits, walked until it lands below ``count`` (Kensler 2013's scheme)."""
    mask = count - wp.uint32(1)
    mask = mask | (mask >> wp.uint32(1))
    mask = mask | (mask >> wp.uint32(2))
    mask = mask | (mask >> wp.uint32(4))
    mask = mask | (mask >> wp.uint32(8))
    mask = mask | (mask >> wp.uint32(16))
    x = index
    done = bool(False)
    while not done:
        x = (x ^ seed) & mask
        x = (x * SHUFFLE_1) & mask
        x = x ^ ((x & mask) >> wp.uint32(4))
        x = (x * SHUFFLE_2) & mask
        x = x ^ ((seed >> wp.uint32(16)) & mask)
        x = x ^ ((x & mask) >> wp.uint32(1))
        x = (x * SHUFFLE_3) & mask
        x = x ^ ((x & mask) >> wp.uint32(11))
        x = (x * SHUFFLE_4) & mask
        x = x ^ ((x & mask) >> wp.uint32(2))
        done = x < count
    return x
