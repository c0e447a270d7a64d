"""Quality knobs of a bake, with defaults that meet the documented accuracy.

Lengths are in stage units unless the name says otherwise.
"""

from dataclasses import asdict, dataclass

# Ray-sample sequences (warprad.sampling), by name; kernels take the position.
SAMPLERS = ("sobol", "kronecker", "random")


@dataclass(frozen=True)
class BakeSettings:
    # Longest patch edge as a fraction of the scene's bounding-box diagonal.
    # 1/24 keeps the analytic test cases (unit squares) within 1 %.
    patch_size_rel: float = 1.0 / 24.0
    # Absolute longest patch edge in stage units; overrides patch_size_rel.
    patch_size: float | None = None
    # Cosine-distributed rays cast from each patch to estimate its row of F.
    rays_per_patch: int = 512
    # "rays": Monte Carlo rows (warprad.formfactors); "analytic": rows the rays show
    # unoccluded get the contour-integral factors of warprad.viewfactors (O(n^2)
    # pair tests: for view-factor matrices of moderate size).
    form_factors: str = "rays"
    # Ray samples (warprad.sampling): "sobol" (scrambled Sobol pairs), "kronecker"
    # (a rotated R4 sequence, the default before) or "random" (independent rays).
    sampler: str = "sobol"
    # Stop Gauss-Seidel when max|residual| / max|E| falls below this.
    tolerance: float = 1e-5
    max_iterations: int = 10000
    # "gauss-seidel", "sor" (with sor_omega) or "jacobi"; see warprad.solver.
    solver: str = "gauss-seidel"
    sor_omega: float = 1.0
    # Remove the slow uniform error mode after each sweep (fast as rho -> 1).
    coarse_correction: bool = True
    # Solver arithmetic: "float64" (default) or "float32" (only to show why not).
    solver_precision: str = "float64"
    seed: int = 0
    # Shadow rays per patch to points on small emitters (direct light; 0 turns it
    # off); None: rays_per_patch / 2, so one knob sets the noise. Half rather than a
    # quarter: inside a sphere of small emitting faces the direct estimate's noise fell
    # from 0.73 % to 0.47 % RMS per patch and the worst face from 0.80 % to 0.39 %
    # (part of that is the MIS hemisphere share's noise cancelling the indirect
    # term's there); on the Cornell grid it changed nothing measurable.
    emitter_samples_per_patch: int | None = None
    # Adaptive refinement (warprad.refine): a pilot bake with an eighth of the rays
    # finds faces where neighbouring patches differ by more than this fraction
    # of the display level; the bake then cuts them refine_factor times finer.
    # None turns it off.
    refine_threshold: float | None = 0.2
    refine_factor: int = 2
    # Drop form-factor links below this F (dimensionless) to save memory; the
    # bound on the change of B is reported (summary "link_threshold_error_bound").
    # None keeps every link: below one ray (1 / rays_per_patch) nothing is stored
    # anyway, and above it the dropped links carry a large share of each row.
    # Neither this cut nor hierarchical cluster links (warprad.bench_links) store
    # fewer bytes for the error than fewer rays do (Cornell grid: order-1 clusters
    # at theta 0.5, 13.2 MB for 0.38 % RMS; 256 rays, 9.4 MB for 0.36 %).
    link_threshold: float | None = None
    # Shadow rays per patch towards each UsdLux DistantLight (sun).
    sun_rays_per_patch: int = 64
    # Rays per patch of each textured dome light's sky pass (warprad.dome), half
    # cosine-distributed and half drawn from the map.
    dome_rays_per_patch: int = 256
    # USD time code at which geometry, transforms and materials are read.
    time: float | None = None
    # Faces meeting at a dihedral angle above this are not smoothed together
    # in the vertex radiosity (the displayColor and the preview).
    crease_angle_deg: float = 30.0
    # Texture images (warprad.images) larger than this many megapixels (10^6 pixels) are
    # refused from their header (or read at their largest MIP level within it): a
    # 64-Mpx RGBA image is 1 GB as float32, and a PNG of a few hundred KB can claim gigapixels.
    max_texture_megapixels: float = 64.0
    # Warp device for the kernels ("cpu", "cuda:0", ...).
    device: str = "cpu"

    def as_dict(self) -> dict:
        return {k: v for k, v in asdict(self).items() if v is not None}
