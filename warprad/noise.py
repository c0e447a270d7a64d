"""Sampling noise of a bake: the standard error of each patch's and face's radiosity.

Every estimate a bake makes is a mean or a sum over its own random samples:
row i's gather G_i = sum_j F_ij B_j is the mean over the patch's N_i uncovered
rays of X = the B of the patch a ray hits (the dome's radiance L if it escapes,
0 if it is blocked); the small emitters' direct light D_i is a sum of MIS
samples of two strategies (warprad.direct); a sun's light is a mean over
shadow rays (warprad.sky), a textured dome's the sum of two MIS strategies'
means (warprad.dome). For independent samples the variance of each
follows from the samples' second moment:

    Var G_i = (sum_j F_ij B_j^2 + esc_i L^2 - (G_i + esc_i L)^2) / (N_i - 1)

and the noise a patch adds to its own radiosity is, to first order,
sigma_i = rho_i sqrt(Var G_i + Var D_i + Var H_ext,i) (H_ext: suns and textured domes), in the units of B
(radiance), per channel. A face's patches draw their own rays, so a face
value's is sqrt(sum_i (a_i sigma_i)^2) / A_face (a_i: the patch's visible area,
as in the face value). Rows from --form-factors analytic have no noise.

Left out: the noise other patches' rows pass on through the solve, which
averages out over the many patches each row gathers from. With independent
rays (``--sampler random``) the seed-to-seed spread of patches and faces over
10 seeds is 0.9-1.1x this estimate (median; tests/test_noise.py). The default
Sobol rays are not independent and spread less, about 0.3-0.45x of it, so for
them it is an upper estimate, not a standard error.
"""

import numpy as np

from .sparse import FormFactors, form_factor_product


def variance_of_mean(mean, mean_square, samples):
    """Unbiased variance of the mean of ``samples`` independent values, from their mean and mean square.

    Bessel's correction: the spread is measured about the estimated mean. ``samples``
    may be an array (broadcast); fewer than 2 count as 2.
    """
    n = np.maximum(np.asarray(samples, dtype=np.float64), 2.0)
    return np.maximum(mean_square - mean**2, 0.0) / (n - 1.0)


def patch_noise(
    ff: FormFactors, radiosity, rho, dome_radiance=None, incident_variance=None, device="cpu", moments=None
) -> np.ndarray:
    """(n, channels) standard error of each patch's B from its own samples (radiance).

    ``radiosity``, ``rho``: the solve's (n, channels), 1 or 3 channels;
    ``dome_radiance``: (3,) or None; ``incident_variance``: (n, 3) variance of
    light estimated outside F (direct light from small emitters, suns), or None; ``moments``:
    (F B, F B^2) when the caller has them (warprad.transport_cache), else they are computed.
    """
    b = np.asarray(radiosity, dtype=np.float64)
    channels = b.shape[1]
    if moments is None:
        moments = form_factor_product(ff, b, device), form_factor_product(ff, b * b, device)
    first, second = moments
    if dome_radiance is not None:
        escaped, sky = (
            ff.escaped.astype(np.float64)[:, None],
            np.asarray(dome_radiance, dtype=np.float64)[None, :channels],
        )
        first, second = first + escaped * sky, second + escaped * sky**2
    covered = ff.covered.astype(np.float64) if ff.covered is not None else np.zeros(ff.count)
    variance = variance_of_mean(first, second, (ff.rays_per_patch * (1.0 - covered))[:, None])
    if ff.analytic is not None:
        variance[ff.analytic] = 0.0
    if incident_variance is not None:
        variance += incident_variance[:, :channels]
    return np.asarray(rho, dtype=np.float64) * np.sqrt(variance)


def face_noise(face, area, covered, sigma, face_count: int) -> np.ndarray:
    """(F, 3) standard error of each face value from its patches' (F, 3) ``sigma``, patches independent.

    ``area``: patch areas; ``covered``: the buried fraction of each patch, or None
    (its part of the face value is the exact emission, without noise).
    """
    buried = np.zeros(len(area)) if covered is None else np.asarray(covered, dtype=np.float64)
    weight = np.asarray(area, dtype=np.float64) * (1.0 - buried)
    total = np.bincount(face, weights=area, minlength=face_count)
    spread = np.stack(
        [np.bincount(face, weights=(weight * sigma[:, c]) ** 2, minlength=face_count) for c in range(sigma.shape[1])],
        axis=1,
    )
    return np.sqrt(spread) / np.maximum(total, 1e-300)[:, None]


DARK_FRACTION = 0.01  # faces darker than this fraction of the display level are judged against it


def relative_face_noise(face_noise_values, face_radiosity, emitting, display_level=0.0) -> tuple[float, float]:
    """(median, max) over non-emitting lit faces of the face noise (standard error, brightest channel) relative to
    the face's brightest channel, or to DARK_FRACTION x ``display_level`` (the radiance displayed as white) where
    the face is darker than that: a relative error grows without bound as a value goes to 0 (a face at a block's
    foot whose cluster's noise it carries), and below 1 % of white it is not what a viewer sees."""
    level = face_radiosity.max(axis=1)
    lit = ~emitting & (level > 0)
    if not lit.any():
        return 0.0, 0.0
    relative = face_noise_values[lit].max(axis=1) / np.maximum(level[lit], DARK_FRACTION * display_level)
    return float(np.median(relative)), float(relative.max())
