"""``bake()``: the whole pipeline as one call, stage by stage, timed.

USD in -> scene -> patches -> form factors -> solver -> interpolation; the
returned :class:`BakeResult` writes the USD layer and the PNG preview.
"""

import os
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace

import numpy as np
import warp as wp

from . import direct, formfactors, noise, preview, sky, solver
from .errors import WarpradError
from .formfactors import FormFactors, RayScene, compute_form_factors, drop_small_links
from .interpolate import face_values, source_point_values, vertex_radiosity, vertex_stencil
from .patches import Patches, corner_attribute, make_patches
from .refine import faces_to_refine
from .scene import Scene
from .settings import SAMPLERS, BakeSettings
from .solver import SolveResult, solve_radiosity
from .transport_cache import Transport
from .usd_in import MAX_RHO, read_scene
from .usd_textures import patch_means
from .warp_setup import init_warp


FORM_FACTOR_METHODS = ("rays", "analytic")


@dataclass
class BakeResult:
    """Everything a bake produced. Radiosity arrays are RGB outgoing radiance."""

    scene: Scene
    patches: Patches
    form_factors: FormFactors
    solve: SolveResult
    settings: BakeSettings
    patch_radiosity: np.ndarray  # (n, 3)
    face_radiosity: np.ndarray  # (F, 3)
    vertex_radiosity: np.ndarray  # (V, 3) on the welded patch vertices
    point_radiosity: np.ndarray  # (P, 3) on the scene's source points
    display_scale: float  # displayColor = clip(radiosity * display_scale, 0, 1)
    ray_scene: RayScene
    external_incident: np.ndarray | None = None  # (n, 3) radiance arriving from the dome and suns
    # Sampling noise (warprad.noise): standard error of each patch's and face's radiosity from
    # its own rays, radiance; an upper estimate for the default Sobol rays.
    patch_noise: np.ndarray | None = None  # (n, 3)
    face_noise: np.ndarray | None = None  # (F, 3)
    patch_rho: np.ndarray | None = None  # (n, 3) reflectance per patch (textures averaged)
    patch_emission: np.ndarray | None = None  # (n, 3) emitted radiance per patch
    timings_s: dict = field(default_factory=dict)
    summary: dict = field(default_factory=dict)

    def write(self, output_path, preview_path=None, refined_mesh=False, resolution=512):
        """Write the USD layer (and the PNG preview), each whole or not at all."""
        from .usd_out import write_outputs

        write_outputs(self, output_path, preview_path, refined_mesh, resolution)


    def face_form_factors(self):
        """Face-to-face view factors F_IJ = sum_{i in I} A_i F_ij / A_I as a scipy CSR matrix.

        Faces are numbered as in the scene (``scene.meshes`` gives each mesh's
        range); rows of emitter-only UsdLux lights are included. Areas are the
        visible ones (parts buried under other geometry left out).
        """
        import scipy.sparse

        ff, p = self.form_factors, self.patches
        rows = np.repeat(np.arange(ff.count), np.diff(ff.indptr))
        n = self.scene.face_count
        visible = visible_area(p, ff)
        flow = scipy.sparse.coo_matrix((visible[rows] * ff.values, (p.face[rows], p.face[ff.indices])), shape=(n, n)).tocsr()
        area = np.bincount(p.face, weights=visible, minlength=n)
        return scipy.sparse.diags(np.divide(1.0, area, out=np.zeros(n), where=area > 0)) @ flow

    def export_form_factors(self, path):
        """Write the patch form factors (CSR), patch areas and the patch -> face map as .npz.

        Arrays: ``indptr``, ``indices``, ``values`` (F_ij, dimensionless, row i
        = fraction of patch i's emitted power reaching j), ``patch_area``
        (stage units^2), ``patch_face`` (global face index), ``mesh_paths`` and
        ``mesh_first_face`` (face ranges per mesh), ``escaped``, ``blocked`` and
        ``covered`` (buried fraction; rows are per visible area) per patch, and
        ``meters_per_unit``. Written whole or not at all.
        """
        import io

        from .usd_out import _write_atomic

        ff, p = self.form_factors, self.patches
        arrays = {
            "indptr": ff.indptr, "indices": ff.indices, "values": ff.values, "patch_area": p.area, "patch_face": p.face,
            "mesh_paths": np.array([m.prim_path for m in self.scene.meshes]),
            "mesh_first_face": np.array([m.first_face for m in self.scene.meshes]),
            "escaped": ff.escaped, "blocked": ff.blocked, "covered": ff.covered,
            "meters_per_unit": np.float64(self.scene.meters_per_unit),
        }
        buffer = io.BytesIO()
        np.savez_compressed(buffer, **arrays)
        _write_atomic(path, lambda f: f.write(buffer.getvalue()))


class _Timer:
    def __init__(self):
        self.timings_s = {}

    @contextmanager
    def stage(self, name):
        start = time.perf_counter()
        yield
        self.timings_s[name] = self.timings_s.get(name, 0.0) + time.perf_counter() - start


def load_kernels(device, analytic: bool = False):
    """Compile every kernel module a bake launches, or load it from Warp's kernel cache, one module per core.

    ``analytic`` adds warprad.viewfactors (otherwise compiled when first asked for).
    """
    modules = [formfactors, solver, preview, sky, direct]
    if analytic:
        from . import viewfactors

        modules.append(viewfactors)
    wp.force_load(device=device, modules=[wp.get_module(m.__name__) for m in modules], max_workers=os.cpu_count() or 1)


def bake(stage_or_path, settings: BakeSettings | None = None, progress=None, cache=None, cache_max_gb: float | None = None,
         **overrides) -> BakeResult:
    """Bake radiosity for a USD stage (a ``Usd.Stage`` or a file path).

    ``settings`` (or keyword overrides of :class:`BakeSettings` fields) sets the
    quality knobs; ``progress(stage_name, fraction)`` is called on long stages.
    ``cache``: a folder of traced transport (warprad.transport_cache): when it holds
    this geometry and these ray settings, the bake only re-solves with the stage's
    current light and colour; otherwise it traces and stores what the rays found
    (``cache_max_gb``: prune the folder's oldest entries beyond this size).
    """
    settings = replace(settings or BakeSettings(), **overrides)
    timer = _Timer()
    with timer.stage("read_usd"):
        scene = read_scene(stage_or_path, settings.time)
    with timer.stage("kernel_load"):
        device = init_warp(settings.device)
        load_kernels(device)
    patch_size = settings.patch_size or settings.patch_size_rel * scene.diagonal()
    if not patch_size > 0:
        raise WarpradError(scene.source_path, "the scene has no extent (all points coincide)")
    if settings.form_factors not in FORM_FACTOR_METHODS:
        raise WarpradError(scene.source_path, f"unknown form-factor method '{settings.form_factors}' (choose from rays, analytic)")
    if settings.sampler not in SAMPLERS:
        raise WarpradError(scene.source_path, f"unknown sampler '{settings.sampler}' (choose from {', '.join(SAMPLERS)})")
    # --- transport cache hook (warprad.transport_cache) ---
    store = None
    if cache is not None:
        from .transport_cache import TransportCache

        store = TransportCache(cache, cache_max_gb)
        with timer.stage("cache_lookup"):
            hit = store.lookup(scene, settings, patch_size)
        if hit is not None:
            return store.relight(hit, scene, settings, device, timer)
    # --- end of the hook ---
    refinement = None
    if settings.refine_threshold:
        with timer.stage("refine_pilot"):
            refinement = _pilot_refinement(scene, settings, device, patch_size)
    result, transport = _bake_patches(scene, settings, device, patch_size, refinement, timer, progress)
    result.summary["refined_faces"] = 0 if refinement is None else int((refinement > 1).sum())
    if store is not None:  # the cache hook again: keep what the rays found
        with timer.stage("cache_store"):
            store.store(transport, scene, settings, patch_size, result)
    return result


def _pilot_refinement(scene, settings, device, patch_size):
    """(F,) subdivision factor per face from a pilot bake at an eighth of the rays (32 at least), or None.

    The pilot only has to find steep steps (20 % of the display level by
    default), well above its noise, so it also stops at a 1e-3 residual.
    """
    pilot_rays = max(settings.rays_per_patch // 8, min(settings.rays_per_patch, 32))  # fewer are too noisy to judge steps
    pilot_settings = replace(settings, rays_per_patch=pilot_rays, tolerance=max(settings.tolerance, 1e-3), form_factors="rays",
                             link_threshold=None)
    pilot, _ = _bake_patches(scene, pilot_settings, device, patch_size, None, _Timer(), None)
    refine = faces_to_refine(pilot.patches, pilot.patch_radiosity, pilot.patch_emission, 1.0 / pilot.display_scale,
                             settings.refine_threshold, scene.face_count)
    return np.where(refine, settings.refine_factor, 1) if refine.any() else None


def _bake_patches(scene, settings, device, patch_size, refinement, timer, progress) -> tuple[BakeResult, Transport]:
    """Patches -> form factors -> light -> solve -> interpolation, timed stage by stage."""
    with timer.stage("patches"):
        patches = make_patches(scene, patch_size, settings.crease_angle_deg, refinement)
        patch_rho, patch_emission = patch_materials(scene, patches)
    with timer.stage("bvh_build"):
        ray_scene = RayScene(patches, device)
    with timer.stage("form_factors"):
        report = (lambda f: progress("form factors", f)) if progress else None
        plan = direct.plan_emitter_sampling(scene, patches, patch_emission, _light_samples(settings), settings.rays_per_patch, device)
        ff = compute_form_factors(patches, settings.rays_per_patch, settings.seed, device, report, ray_scene, settings.sampler,
                                  plan.kernel_view if plan else None)
        if settings.form_factors == "analytic":
            from .viewfactors import analytic_rows  # compiled only when asked for

            ff = analytic_rows(ff, ray_scene, patches.area)
        if settings.link_threshold:
            ff = drop_small_links(ff, settings.link_threshold)
    with timer.stage("external_light"):
        exposures = sky.sun_exposures(scene, ray_scene, settings.sun_rays_per_patch, settings.seed, settings.sampler)
    with timer.stage("direct_light"):
        coefficients = direct.direct_coefficients(plan, ff, ray_scene, settings.seed, settings.sampler) if plan else None
    transport = Transport(patches, ff, plan, coefficients, exposures, refinement)
    return shade(scene, settings, transport, ray_scene, patch_rho, patch_emission, timer), transport


def shade(scene, settings, transport: Transport, ray_scene, patch_rho, patch_emission, timer, relit_solve=None) -> BakeResult:
    """What the rays found (``transport``) lit and coloured: light from outside and from small emitters,
    the solve, its noise and the interpolated values. A full bake and a cache hit both end here.

    ``relit_solve(rho, emission)``: a cache hit's solve from stored iterates (warprad.transport_cache),
    giving (SolveResult, (F B, F B^2), F (1 - rho)), or None where it cannot; then the solve runs here.
    """
    patches, ff, plan = transport.patches, transport.form_factors, transport.plan
    with timer.stage("external_light"):
        external, sun_variance = sky.incident_from_exposures(scene, patches.count, ff.escaped, transport.sun_exposures,
                                                             settings.sun_rays_per_patch)
    with timer.stage("direct_light"):
        solved_emission, incident, incident_variance, small = _solver_sources(plan, transport.direct, ff, patch_emission, external,
                                                                              sun_variance)
    with timer.stage("solve"):
        rho, emission, channels = _patch_channels(patch_rho, solved_emission, incident)
        relit = relit_solve(rho, emission) if relit_solve is not None else None
        solution, moments, absorption = relit if relit is not None else (solve_radiosity(
            ff, rho, emission, settings.tolerance, settings.max_iterations, ray_scene.device, scene.source_path,
            settings.solver, settings.sor_omega, settings.coarse_correction, visible_area(patches, ff), settings.solver_precision,
        ), None, None)
    with timer.stage("noise"):
        sigma = noise.patch_noise(ff, solution.radiosity, rho, scene.dome_radiance, incident_variance, ray_scene.device, moments)
        sigma = np.broadcast_to(sigma, (patches.count, 3)).copy()
        face_sigma = noise.face_noise(patches.face, patches.area, ff.covered, sigma, scene.face_count)
    with timer.stage("interpolate"):
        patch_b = np.broadcast_to(solution.radiosity, (patches.count, 3)).copy()
        if small is not None:
            patch_b += np.where(small[:, None], patch_emission, 0.0)
        if transport.vertex_stencil is None:
            transport.vertex_stencil = vertex_stencil(patches.corners, patches.vertices)
        faces, vertices, points = _smooth_values(scene, patches, ff, patch_b, patch_emission, transport.vertex_stencil)
    result = BakeResult(
        scene, patches, ff, solution, settings, patch_b, faces, vertices, points,
        display_scale(patch_b, patch_emission, patches.area), ray_scene, external_incident=external,
        patch_rho=patch_rho, patch_emission=patch_emission, patch_noise=sigma, face_noise=face_sigma, timings_s=timer.timings_s,
    )
    result.summary = summarize(result, channels, absorption)
    return result


def _light_samples(settings: BakeSettings) -> int:
    samples = settings.emitter_samples_per_patch
    return max(1, settings.rays_per_patch // 2) if samples is None else samples


def _solver_sources(plan, coefficients, ff, patch_emission, external, external_variance):
    """(emission to solve for, incident light, its estimate's variance, small-emitter mask or None).

    Small emitters' direct light is estimated by MIS (warprad.direct) rather
    than through F; their emission is added back after the solve.
    """
    if plan is None:
        return patch_emission, external, external_variance, None
    radiance = direct.group_radiance(plan.group, plan.group_count, patch_emission)
    direct_light, direct_variance = direct.direct_incident(coefficients, radiance, ff.covered)
    incident = direct_light if external is None else external + direct_light
    variance = direct_variance if external_variance is None else external_variance + direct_variance
    return np.where(plan.small[:, None], 0.0, patch_emission), incident, variance, plan.small


def _smooth_values(scene, patches, ff, patch_b, patch_emission, stencil=None):
    """Face values (buried parts keep B = E: they receive nothing), patch-vertex and scene-point values."""
    covered = ff.covered[:, None]
    faces = face_values(patches.face, patches.area, (1 - covered) * patch_b + covered * patch_emission, scene.face_count)
    vertices = vertex_radiosity(patches.corners, patches.vertices, patch_b, stencil)
    return faces, vertices, source_point_values(patches.vertex_source_point, vertices, len(scene.points))


def visible_area(patches: Patches, ff: FormFactors) -> np.ndarray:
    """Patch areas less what lies buried under other geometry (stage units^2)."""
    return patches.area * (1.0 - ff.covered) if ff.covered is not None else patches.area


def patch_materials(scene: Scene, patches: Patches):
    """Per-patch rho and E: the face's, or the mean of its texture over the patch."""
    rho = scene.face_rho[patches.face]
    emission = scene.face_emission[patches.face]
    if scene.textures:
        uv = corner_attribute(patches, scene.triangle_uv)
        for kind, faces, texture in scene.textures:
            sel = np.flatnonzero(np.isin(patches.face, faces) & np.all(np.isfinite(uv), axis=(1, 2)))
            values = patch_means(texture, uv[sel])
            if kind == "rho":
                rho[sel] = np.clip(values, 0.0, MAX_RHO)
            else:
                emission[sel] = np.maximum(values, 0.0)
    return rho, emission


def _patch_channels(rho, emission, external=None):
    """The solver's rho and E (+ rho x light from outside); one channel when all is grey."""
    if external is not None:
        emission = emission + rho * external
    grey = np.all(rho == rho[:, :1]) and np.all(emission == emission[:, :1])
    return (rho[:, :1], emission[:, :1], 1) if grey else (rho, emission, 3)


def display_scale(patch_b, patch_emission, area) -> float:
    """1 / the 99th area-weighted percentile of the brightest channel on non-emitting patches."""
    lit = ~np.any(patch_emission > 0, axis=1)
    values = patch_b[lit].max(axis=1) if np.any(lit) else patch_b.max(axis=1)
    weights = area[lit] if np.any(lit) else area
    if values.size == 0 or values.max() <= 0:
        return 1.0
    order = np.argsort(values)
    cumulative = np.cumsum(weights[order])
    level = values[order][np.searchsorted(cumulative, 0.99 * cumulative[-1])] if cumulative[-1] > 0 else values.max()
    return float(1.0 / level) if level > 0 else float(1.0 / values.max())


def energy_balance(result: BakeResult, absorption=None) -> dict:
    """Power bookkeeping in units of radiance x area x pi (watts if radiance is W/(sr m^2)).

    Power leaving patch i is pi A_i B_i; its rays split it into what reaches
    each patch j (F_ij), what escapes and what is blocked behind back faces.
    ``absorbed`` is sum_j (1 - rho_j) x the power reaching j, so
    emitted = absorbed + escaped + blocked up to ``relative_imbalance`` =
    sum_j rho_j (power reaching j - pi A_j sum_k F_jk B_k) / emitted: the
    estimator's reciprocity error (plus the solver's residual), summed over channels.
    ``absorption``: F (1 - rho) (n, 3) when the caller has it (a transport-cache hit).
    """
    ff, p = result.form_factors, result.patches
    b = result.patch_radiosity
    visible = visible_area(p, ff)[:, None]
    leaving = np.pi * visible * b
    rho = result.patch_rho
    emitted = float(np.pi * (p.area[:, None] * result.patch_emission).sum())
    # sum_j (1 - rho_j) sum_i F_ij leaving_i, gathered row by row as sum_i leaving_i (F (1 - rho))_i.
    if absorption is None:
        absorption = solver.form_factor_product(ff, 1.0 - rho, result.ray_scene.device)
    absorbed = float((leaving * absorption).sum())
    escaped = float((leaving * ff.escaped[:, None]).sum())
    buried = np.pi * (p.area[:, None] - visible) * result.patch_emission  # emitted where nothing can see it
    blocked = float((leaving * ff.blocked[:, None]).sum() + buried.sum())
    dropped = float((leaving * ff.dropped[:, None]).sum()) if ff.dropped is not None else 0.0  # below the link threshold
    external = 0.0
    if result.external_incident is not None:  # sky and sun: what arrives, and what of it is absorbed at once
        external = float(np.pi * (p.area[:, None] * result.external_incident).sum())
        absorbed += float(np.pi * (p.area[:, None] * (1.0 - rho) * result.external_incident).sum())
    source = emitted + external
    imbalance = (source - absorbed - escaped - blocked - dropped) / source if source > 0 else 0.0
    return {"emitted": emitted, "external": external, "absorbed": absorbed, "escaped": escaped, "blocked": blocked, "dropped": dropped,
            "relative_imbalance": imbalance}


def link_threshold_error_bound(result: BakeResult) -> float:
    """Bound on max|B - B_all links| / max|B| from dropping links: max_i(rho_i d_i) / (1 - q)."""
    dropped = result.form_factors.dropped
    if dropped is None:
        return 0.0
    worst = float(np.max(result.patch_rho.max(axis=1) * dropped, initial=0.0))
    return worst / max(1.0 - result.solve.contraction, 1e-300)


def summarize(result: BakeResult, channels: int, absorption=None) -> dict:
    s = result.solve
    emitting = np.any(result.scene.face_emission > 0, axis=1)
    noise_median, noise_max = noise.relative_face_noise(result.face_noise, result.face_radiosity, emitting)
    return {
        "meshes": len(result.scene.meshes),
        "faces": result.scene.face_count,
        "patches": result.patches.count,
        "patch_size": result.patches.patch_size,
        "channels": channels,
        "form_factor_links": result.form_factors.nnz,
        "rays_cast": result.form_factors.rays_cast,
        "solver": s.method,
        "solver_iterations": s.iterations,
        "solver_relative_residual": s.relative_residual,
        "solver_relative_error_bound": s.relative_error_bound,
        "face_noise_relative_median": noise_median,
        "face_noise_relative_max": noise_max,
        "link_threshold_error_bound": link_threshold_error_bound(result),
        "analytic_rows": int(result.form_factors.analytic.sum()) if result.form_factors.analytic is not None else 0,
        "energy": energy_balance(result, absorption),
        "display_scale": result.display_scale,
        "warnings": len(result.scene.warnings),
    }


def cache_line(status: dict) -> str:
    """The transport cache's outcome in one line: a relight, or a miss and why."""
    if not status.get("hit"):
        return f"miss ({status.get('reason')}): traced" + (" and stored" if status.get("stored") else "")
    line = "hit: re-solved with the stage's light and colour, no rays cast"
    if status.get("refinement_reused"):
        changed = status.get("refine_test_changed_faces")
        line += ", the cached refinement reused" + (f" ({changed} faces would be judged differently under this light)"
                                                     if changed else "")
    return line


def print_summary(result: BakeResult, stream=sys.stdout):
    s, e = result.summary, result.summary["energy"]
    lines = [
        f"patches            {s['patches']} (from {s['faces']} faces in {s['meshes']} meshes, patch size {s['patch_size']:.4g}, "
        f"{s.get('refined_faces', 0)} faces refined)",
        f"form-factor links  {s['form_factor_links']} ({s['form_factor_links'] / max(s['patches'], 1):.1f} per patch)"
        + (f", links below the threshold dropped: |dB|/max B <= {s['link_threshold_error_bound']:.2e}" if s["link_threshold_error_bound"] else "")
        + (f", {s['analytic_rows']} rows analytic" if s["analytic_rows"] else ""),
        f"rays cast          {s['rays_cast']}",
        f"solver             {s['solver_iterations']} {s['solver']} sweeps, {s['channels']} channel(s), relative residual "
        f"{s['solver_relative_residual']:.2e}, error bound {s['solver_relative_error_bound']:.2e}",
        f"sampling noise     face standard error {100 * s['face_noise_relative_median']:.2g} % median, "
        f"{100 * s['face_noise_relative_max']:.2g} % max (independent-ray estimate: an upper one for the default Sobol rays)",
        f"energy balance     emitted {e['emitted']:.4g}" + (f" + sky/sun {e['external']:.4g}" if e["external"] else "")
        + f" = absorbed {e['absorbed']:.4g} + escaped {e['escaped']:.4g} "
        f"+ blocked {e['blocked']:.4g}" + (f" + dropped links {e['dropped']:.4g}" if e["dropped"] else "") + f" (imbalance {100 * e['relative_imbalance']:+.3f} %)",
        "time per stage     " + ", ".join(f"{k} {v:.2f}s" for k, v in result.timings_s.items()),
    ]
    if "transport_cache" in s:  # warprad.transport_cache
        lines.insert(-1, "transport cache    " + cache_line(s["transport_cache"]))
    print("\n".join(lines), file=stream)
