"""Quality knobs of a bake, with defaults that meet the documented accuracy.

Lengths are in stage units unless the name says otherwise. ``BakeSettings``
checks every field when it is made, with the messages the command line prints
(each names its flag and its field), so the Python API refuses what the CLI refuses.
"""

import math
import numbers
from dataclasses import asdict, dataclass

from .errors import WarpradError

# The allowed values of the fields that name a method; argparse offers these.
# Ray-sample sequences (warprad.sampling), by name; kernels take the position.
SAMPLERS = ("sobol", "kronecker", "random")
FORM_FACTOR_METHODS = ("rays", "analytic")
SOLVER_METHODS = ("gauss-seidel", "sor", "jacobi")
SOLVER_PRECISIONS = ("float64", "float32")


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
    # (a rotated R4 sequence) or "random" (independent rays).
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
    # off); None: rays_per_patch / 2, so one knob sets the noise (docs/method.md
    # gives the measured case for a half rather than a quarter).
    emitter_samples_per_patch: int | None = None
    # Adaptive refinement (warprad.refine): a pilot bake with an eighth of the rays
    # finds faces where neighbouring patches differ by more than this fraction
    # of the display level; the bake then cuts them refine_factor times finer.
    # None turns it off.
    refine_threshold: float | None = 0.2
    refine_factor: int = 2
    # Further pilots that split refined clusters of small faces again where they are still steep,
    # each by refine_factor, down to single faces (warprad.pipeline); 0: one refinement pass.
    refine_depth: int = 6
    # Drop form-factor links below this F (dimensionless) to save memory; the
    # bound on the change of B is reported (summary "link_threshold_error_bound").
    # None keeps every link: below one ray (1 / rays_per_patch) nothing is stored
    # anyway, and above it the dropped links carry a large share of each row.
    # Fewer rays store fewer bytes for the same error than this cut does
    # (docs/benchmarks.md, link storage).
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
    # Neighbouring source faces smaller than the patch size are grouped into one patch
    # when their normals lie within a cone of this full angle (warprad.clusters,
    # docs/dense-meshes.md). None: one patch per source triangle, as before clustering.
    cluster_cone_deg: float | None = 12.0
    # A cluster whose member triangles are coplanar is traced through a triangulation of their union,
    # fewer triangles covering the same region (warprad.ray_merge, docs/dense-meshes.md). False: through
    # its member source triangles.
    merge_coplanar_rays: bool = True
    # Texture images (warprad.images) larger than this many megapixels (10^6 pixels) are
    # refused from their header (or read at their largest MIP level within it): a
    # 64-Mpx RGBA image is 1 GB as float32, and a PNG of a few hundred KB can claim gigapixels.
    max_texture_megapixels: float = 64.0
    # Warp device for the kernels ("cpu", "cuda:0", ...).
    device: str = "cpu"
    # Memory budget in GB (1e9 bytes): a bake whose estimate (warprad.preflight) exceeds it
    # fails before allocating. None: 80 % of the memory available when the bake starts.
    max_memory_gb: float | None = None
    # USD composition problems (unresolved references, payloads, sublayers, assets) are
    # warnings; strict makes them errors.
    strict: bool = False
    # A stage where nothing emits bakes black at once, without patches or rays. True traces its
    # form factors anyway: for view factors (BakeResult.face_form_factors, --export-form-factors,
    # which sets it).
    trace_without_light: bool = False

    def __post_init__(self):
        _positive(self, "patch_size_rel")
        _positive(self, "patch_size", optional=True)
        _at_least(self, "rays_per_patch", 1)
        _one_of(self, "form_factors", FORM_FACTOR_METHODS)
        _one_of(self, "sampler", SAMPLERS)
        _positive(self, "tolerance")
        _at_least(self, "max_iterations", 1)
        _one_of(self, "solver", SOLVER_METHODS)
        if not (_is_real(self.sor_omega) and 0 < self.sor_omega < 2):
            _refuse("sor_omega", "must be in (0, 2)", self.sor_omega)
        _boolean(self, "coarse_correction")
        _boolean(self, "trace_without_light")
        _one_of(self, "solver_precision", SOLVER_PRECISIONS)
        if not _is_integer(self.seed):
            _refuse("seed", "must be an integer", self.seed)
        _at_least(self, "emitter_samples_per_patch", 0, optional=True)
        _positive(self, "refine_threshold", optional=True)
        _at_least(self, "refine_factor", 2)
        _at_least(self, "refine_depth", 0)
        _positive(self, "link_threshold", optional=True)
        _at_least(self, "sun_rays_per_patch", 1)
        _at_least(self, "dome_rays_per_patch", 1)
        _positive(self, "max_texture_megapixels")
        if self.time is not None and not (_is_real(self.time) and math.isfinite(self.time)):
            _refuse("time", "must be a finite time code", self.time)
        if not (_is_real(self.crease_angle_deg) and 0 <= self.crease_angle_deg <= 180):
            _refuse("crease_angle_deg", "must be in [0, 180] degrees", self.crease_angle_deg)
        if self.cluster_cone_deg is not None and not (
            _is_real(self.cluster_cone_deg) and 0 < self.cluster_cone_deg < 180
        ):
            _refuse(
                "cluster_cone_deg",
                "must be in (0, 180) degrees, or None for one patch per source triangle",
                self.cluster_cone_deg,
            )
        _boolean(self, "merge_coplanar_rays")
        if not isinstance(self.device, str) or not self.device:
            _refuse("device", "must name a Warp device, e.g. cpu or cuda:0", self.device)
        _positive(self, "max_memory_gb", optional=True)
        _boolean(self, "strict")

    def emitter_samples(self) -> int:
        """Shadow rays per patch to small emitters: ``emitter_samples_per_patch``, or half the rays (at least 1)."""
        samples = self.emitter_samples_per_patch
        return max(1, self.rays_per_patch // 2) if samples is None else samples

    def as_dict(self) -> dict:
        return {k: v for k, v in asdict(self).items() if v is not None}


# The command-line flag of each field whose flag is not the field's name.
CLI_FLAGS = {
    "emitter_samples_per_patch": "--emitter-samples",
    "crease_angle_deg": "--crease-angle",
    "coarse_correction": "--no-coarse-correction",
    "max_memory_gb": "--max-memory",
    "cluster_cone_deg": "--cluster-cone",
    "merge_coplanar_rays": "--no-ray-merge",
}


def cli_flag(name: str) -> str:
    return CLI_FLAGS.get(name, "--" + name.replace("_", "-"))


def _refuse(name, rule, value):
    raise WarpradError(None, f"{cli_flag(name)} {rule} (BakeSettings.{name} = {value!r})")


def _is_real(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _is_integer(value) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _positive(settings, name, optional=False):
    value = getattr(settings, name)
    if value is None and optional:
        return
    if not (_is_real(value) and math.isfinite(value) and value > 0):
        _refuse(name, "must be > 0", value)


def _at_least(settings, name, low, optional=False):
    value = getattr(settings, name)
    if value is None and optional:
        return
    if not (_is_integer(value) and value >= low):
        _refuse(name, f"must be an integer >= {low}", value)


def _boolean(settings, name):
    value = getattr(settings, name)
    if not isinstance(value, bool):
        _refuse(name, "must be True or False", value)


def _one_of(settings, name, allowed):
    value = getattr(settings, name)
    if value not in allowed:
        _refuse(name, f"must be one of {', '.join(allowed)}", value)
