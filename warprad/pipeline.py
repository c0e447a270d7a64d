"""``bake()``: the whole pipeline as one call, stage by stage, timed.

USD in -> scene -> patches -> form factors -> solver -> interpolation; the
returned :class:`~warprad.result.BakeResult` writes the USD layer and the PNG preview.
"""

import os
import time
from contextlib import contextmanager
from dataclasses import dataclass, replace

import numpy as np
import warp as wp

from . import clusters, direct, dome, formfactors, noise, pilot_reuse, preflight, preview, sky, solver, sparse
from .errors import WarpradError
from .formfactors import compute_form_factors
from .interpolate import face_values, source_point_values, vertex_radiosity, vertex_stencil
from .materials import patch_materials
from .patches import Patches, empty_patches, make_patches, vertex_point_pairs
from .raytrace import RAY_OFFSET_REL, RayScene
from .refine import faces_to_refine
from .report import display_scale, summarize
from .result import BakeResult, visible_area
from .scene import Scene
from .settings import BakeSettings
from .solver import SolveResult, solve_radiosity
from .sparse import FormFactors, drop_small_links
from .transport_cache import Transport
from .usd_in import read_scene
from .warp_setup import init_warp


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
    modules = [formfactors, sparse, solver, preview, sky, direct, dome, clusters]
    if analytic:
        from . import viewfactors

        modules.append(viewfactors)
    wp.force_load(device=device, modules=[wp.get_module(m.__name__) for m in modules], max_workers=os.cpu_count() or 1)


def bake(
    stage_or_path,
    settings: BakeSettings | None = None,
    progress=None,
    cache=None,
    cache_max_gb: float | None = None,
    **overrides,
) -> BakeResult:
    """Bake radiosity for a USD stage (a ``Usd.Stage`` or a file path).

    ``settings`` (or keyword overrides of :class:`BakeSettings` fields) sets the
    quality knobs; ``progress(stage_name, fraction)`` is called on long stages.
    ``cache``: a folder of traced transport (warprad.transport_cache): when it holds
    this geometry and these ray settings, the bake only re-solves with the stage's
    current light and colour; otherwise it traces and stores what the rays found
    (``cache_max_gb``: prune the folder's least recently used entries beyond this size).
    """
    settings = replace(settings or BakeSettings(), **overrides)
    timer = _Timer()
    budget = preflight.memory_budget_bytes(settings.max_memory_gb)

    def memory_check(source, triangles):
        preflight.check_stage_memory(
            source,
            triangles,
            settings.rays_per_patch,
            budget,
            clustered=settings.cluster_cone_deg is not None and settings.form_factors != "analytic",
        )

    with timer.stage("read_usd"):
        scene = read_scene(stage_or_path, settings.time, settings.strict, memory_check, settings.max_texture_megapixels)
    patch_size = settings.patch_size or settings.patch_size_rel * scene.diagonal()
    if not patch_size > 0:
        raise WarpradError(scene.source_path, "the scene has no extent (all points coincide)")
    preflight.check_float32_range(scene, RAY_OFFSET_REL)
    if not settings.trace_without_light and not emits_light(scene):
        return _dark_result(scene, settings, patch_size, timer)
    # --- transport cache hook (warprad.transport_cache) ---
    store = hit = None
    if cache is not None:
        from .transport_cache import TransportCache

        store = TransportCache(cache, cache_max_gb)
        with timer.stage("cache_lookup"):
            hit = store.lookup(scene, settings, patch_size)
    # A hit's clusters are the entry's: clustering the faces again would cost more than the relight.
    with timer.stage("clusters"):
        face_cluster = _face_clusters(scene, settings, patch_size) if hit is None else hit.face_cluster()
    preflight.check_bake_memory(scene, settings, patch_size, budget, face_cluster=face_cluster)
    with timer.stage("kernel_load"):
        device = init_warp(settings.device)
        load_kernels(device)
    if hit is not None:
        return _relight(store, hit, scene, settings, device, timer)
    # --- end of the hook ---
    refinement = None
    if settings.refine_threshold:
        with timer.stage("refine_pilot"):
            refinement = _pilot_refinement(scene, settings, device, patch_size)
        if refinement is not None:
            with timer.stage("clusters"):
                refined_clusters, plain = _clusters_and_plain_refinement(scene, settings, patch_size, refinement)
            preflight.check_bake_memory(scene, settings, patch_size, budget, plain, refined_clusters)
    solved = _solve(scene, settings, device, patch_size, refinement, timer, progress)
    result = _finish(solved, timer)
    result.summary["refined_faces"] = 0 if refinement is None else int((refinement > 1).sum())
    # The finest refinement reached: a face's patches (or its cluster's size limits) divided by it.
    result.summary["refine_max_factor"] = 1 if refinement is None else int(refinement.max())
    if store is not None:  # the cache hook again: keep what the rays found
        with timer.stage("cache_store"):
            store.store(solved.transport, scene, settings, patch_size, result)
    return result


def _relight(store, hit, scene: Scene, settings: BakeSettings, device, timer) -> BakeResult:
    """The bake of ``scene`` from a cache entry's transport: no rays (but where the small emitters' balance
    changed), then the same shading, solve and finish a full bake runs."""
    with timer.stage("bvh_build"):
        ray_scene = RayScene(hit.transport.patches, device, scene)
    transport, relit_solve, report = store.relight_inputs(hit, ray_scene, scene, settings, timer)
    solved = shade_solve(scene, settings, transport, ray_scene, hit.patch_rho, hit.patch_emission, timer, relit_solve)
    result = _finish(solved, timer)
    report(result)
    return result


def emits_light(scene: Scene) -> bool:
    """Whether anything can light the stage: an emitting face (UsdLux area lights are emitting faces),
    a dome (uniform or textured) or a sun with radiance above zero."""
    dome = scene.dome_radiance is not None and np.any(np.asarray(scene.dome_radiance) > 0)
    suns = any(np.any(np.asarray(sun.irradiance) > 0) for sun in scene.distant_lights)
    textured = any(np.any(np.asarray(d.radiance) > 0) for d in scene.textured_domes)
    return bool(np.any(scene.face_emission > 0) or dome or suns or textured)


def _dark_result(scene: Scene, settings: BakeSettings, patch_size: float, timer) -> BakeResult:
    """The bake of a stage where nothing emits: every value is exactly 0, known without patches or rays.

    The black layer is written as any other (uniform radiosity per face, displayColor per point);
    the result holds no patches and no form factors, and the preview is black.
    """
    with timer.stage("dark"):
        patches = empty_patches(patch_size)
        ff = FormFactors(
            np.zeros(1, np.int64),
            np.zeros(0, np.int32),
            np.zeros(0, np.float32),
            np.zeros(0, np.float32),
            np.zeros(0, np.float32),
            settings.rays_per_patch,
            0,
            covered=np.zeros(0, np.float32),
        )
        solution = SolveResult(np.zeros((0, 1)), 0, 0.0, 0.0, 0.0, settings.solver)
        faces, points = np.zeros((scene.face_count, 3)), np.zeros((len(scene.points), 3))
        result = BakeResult(
            scene,
            patches,
            ff,
            solution,
            settings,
            np.zeros((0, 3)),
            faces,
            np.zeros((0, 3)),
            points,
            1.0,
            None,
            patch_rho=np.zeros((0, 3)),
            patch_emission=np.zeros((0, 3)),
            patch_noise=np.zeros((0, 3)),
            face_noise=np.zeros((scene.face_count, 3)),
            timings_s=timer.timings_s,
        )
    energy = dict.fromkeys(
        ("emitted", "external", "absorbed", "escaped", "blocked", "dropped", "relative_imbalance"), 0.0
    )
    result.summary = {
        "meshes": len(scene.meshes),
        "faces": scene.face_count,
        "patches": 0,
        "patch_size": patch_size,
        "channels": 1,
        "form_factor_links": 0,
        "rays_cast": 0,
        "solver": settings.solver,
        "solver_iterations": 0,
        "solver_relative_residual": 0.0,
        "solver_relative_error_bound": 0.0,
        "face_noise_relative_median": 0.0,
        "face_noise_relative_max": 0.0,
        "link_threshold_error_bound": 0.0,
        "analytic_rows": 0,
        "energy": energy,
        "display_scale": 1.0,
        "warnings": len(scene.warnings),
        "refined_faces": 0,
        "refine_max_factor": 1,
    }
    return result


# A further pilot costs what a pilot over all the patches costs, whatever it splits: it runs only
# where the faces it may split (refined by the last pilot, still in clusters of several faces) are at
# least this share of the patch count; the others keep the clusters reached.
MIN_SPLIT_SHARE = 0.1


def _pilot_refinement(scene, settings, device, patch_size):
    """(F,) subdivision factor per face from a pilot solve at an eighth of the rays (32 at least), or None.

    The pilot only has to find steep steps (20 % of the display level by
    default), well above its noise, so it also stops at a 1e-3 residual, and
    it ends with its solve: no noise estimate, interpolation or summary.
    Faces of clusters get further pilots at the refinement so far (``refine_depth`` at most), each
    dividing a still-steep multi-face cluster's size limits by refine_factor again.
    """
    pilot_rays = max(
        settings.rays_per_patch // 8, min(settings.rays_per_patch, 32)
    )  # fewer are too noisy to judge steps
    pilot_settings = replace(
        settings,
        rays_per_patch=pilot_rays,
        tolerance=max(settings.tolerance, 1e-3),
        form_factors="rays",
        link_threshold=None,
    )
    pilot = _solve(scene, pilot_settings, device, patch_size, None, _Timer(), None)
    refine = _steep_faces(scene, pilot, settings.refine_threshold)
    if not refine.any():
        return None
    factor = np.where(refine, settings.refine_factor, 1)
    if pilot.patches.clusters is None:
        return factor
    # A refined cluster is only refine_factor times smaller; where it is still steep and holds more
    # than one face, a pilot at the refinement so far splits it again, down to single faces.
    candidates = refine
    for _ in range(settings.refine_depth):
        face_cluster = _face_clusters(scene, settings, patch_size, factor)
        if face_cluster is None:
            break
        faces_per_cluster = np.bincount(face_cluster[face_cluster >= 0])
        splittable = candidates & (face_cluster >= 0) & (faces_per_cluster[np.maximum(face_cluster, 0)] > 1)
        if splittable.sum() < MIN_SPLIT_SHARE * pilot.patches.count:
            break
        # Most patches are those of the last pilot: their rows are taken from it (warprad.pilot_reuse).
        pilot = _solve(scene, pilot_settings, device, patch_size, factor, _Timer(), None, last=pilot)
        candidates = splittable & _steep_faces(scene, pilot, settings.refine_threshold)
        factor = np.where(candidates, factor * settings.refine_factor, factor)
    return factor


def _steep_faces(scene, pilot, threshold) -> np.ndarray:
    """(F,) bool: faces the pilot solution shows a step above ``threshold`` x the display level on
    (warprad.refine's rule; warprad.clusters' where the pilot has clusters)."""
    level = 1.0 / display_scale(pilot.patch_radiosity, pilot.patch_emission, pilot.patches.area)
    if pilot.patches.clusters is None:
        return faces_to_refine(
            pilot.patches, pilot.patch_radiosity, pilot.patch_emission, level, threshold, scene.face_count
        )
    return clusters.faces_to_refine(scene, pilot.patches, pilot.patch_radiosity, pilot.patch_emission, level, threshold)


@dataclass
class _Solved:
    """A bake up to its solve: what the pilot needs, and what the rest of the bake starts from."""

    scene: Scene
    settings: BakeSettings
    patches: Patches
    ray_scene: RayScene
    form_factors: FormFactors
    solution: SolveResult
    patch_rho: np.ndarray  # (n, 3)
    patch_emission: np.ndarray  # (n, 3) emitted radiance
    patch_radiosity: np.ndarray  # (n, 3) B, small emitters' own emission added back
    solver_rho: np.ndarray  # (n, channels) what the solver was given
    channels: int
    external_incident: np.ndarray | None  # (n, 3) radiance arriving from the dome and suns
    incident_variance: np.ndarray | None  # (n, 3) variance of the sampled incident light's estimate
    transport: Transport  # what the rays found (warprad.transport_cache keeps it)
    # From a cache hit's stored iterates: (F B, F B^2) for the noise and F (1 - rho) for the energy balance.
    moments: tuple | None = None
    absorption: np.ndarray | None = None


def _solve(scene, settings, device, patch_size, refinement, timer, progress, last=None) -> _Solved:
    """Patches -> form factors -> light -> solve, timed stage by stage. ``last``: a further pilot's last pilot
    (_Solved), whose rows it keeps where its patches are the last pilot's (warprad.pilot_reuse)."""
    transport, ray_scene, patch_rho, patch_emission = _trace(
        scene, settings, device, patch_size, refinement, timer, progress, last
    )
    return shade_solve(scene, settings, transport, ray_scene, patch_rho, patch_emission, timer)


def _trace(scene, settings, device, patch_size, refinement, timer, progress, last=None):
    """(Transport: what the rays find, the RayScene, patch rho, patch emission): every ray of a bake, or of a
    further pilot the rows ``last`` (the last pilot) does not hold."""
    with timer.stage("patches"):
        patches, patch_rho, patch_emission = _make_patches(scene, settings, patch_size, refinement)
    with timer.stage("bvh_build"):
        ray_scene = RayScene(patches, device, scene)
    with timer.stage("form_factors"):
        report = (lambda f: progress("form factors", f)) if progress else None
        plan = direct.plan_emitter_sampling(
            scene, patches, patch_emission, settings.emitter_samples(), settings.rays_per_patch, device
        )
        emitters = plan.kernel_view if plan else None
        reuse = None
        if last is not None:
            reuse = pilot_reuse.row_reuse(
                scene, last.patches, last.ray_scene.member_cdf, last.transport.plan, patches, ray_scene.member_cdf, plan
            )
        if reuse is None:
            ff = compute_form_factors(ray_scene, patches, settings, emitters, report)
        else:
            traced = compute_form_factors(ray_scene, patches, settings, emitters, rows=reuse.traced)
            ff = pilot_reuse.form_factors(reuse, last.form_factors, traced)
        if settings.form_factors == "analytic":
            from .viewfactors import analytic_rows  # compiled only when asked for

            ff = analytic_rows(ff, ray_scene, patches.area)
        if settings.link_threshold:
            ff = drop_small_links(ff, settings.link_threshold)
    with timer.stage("external_light"):
        if reuse is None:
            exposures = sky.sun_exposures(scene, ray_scene, settings)
            domes = sky.textured_dome_light(scene, ff, ray_scene, settings)
        else:
            traced_suns = sky.sun_exposures(scene, ray_scene, settings, rows=reuse.traced)
            exposures = pilot_reuse.per_light_rows(reuse, last.transport.sun_exposures, traced_suns)
            traced_domes = sky.textured_dome_light(scene, ff, ray_scene, settings, rows=reuse.traced)
            domes = pilot_reuse.per_light_rows(reuse, last.transport.dome_light, traced_domes)
    with timer.stage("direct_light"):
        if not plan:
            coefficients = None
        elif reuse is None:
            coefficients = direct.direct_coefficients(plan, ff, ray_scene, settings)
        else:
            traced_rows = direct.direct_coefficients(plan, traced, ray_scene, settings, rows=reuse.traced)
            coefficients = pilot_reuse.coefficients(reuse, last.transport.direct, traced_rows)
    transport = Transport(patches, ff, plan, coefficients, exposures, refinement, dome_light=domes)
    return transport, ray_scene, patch_rho, patch_emission


def shade_solve(
    scene, settings, transport: Transport, ray_scene, patch_rho, patch_emission, timer, relit_solve=None
) -> _Solved:
    """What the rays found lit and coloured, up to the solve: light from outside and from small emitters
    (linear in their colour and intensity), then the solve. A full bake and a cache hit both run this.

    ``relit_solve(rho, emission)``: a cache hit's solve from stored iterates (warprad.transport_cache),
    giving (SolveResult, (F B, F B^2), F (1 - rho)), or None where it cannot; then the solve runs here.
    """
    patches, ff, plan = transport.patches, transport.form_factors, transport.plan
    with timer.stage("external_light"):
        external, sun_variance = sky.incident_from_exposures(
            scene, patches.count, ff.escaped, transport.sun_exposures, settings.sun_rays_per_patch, transport.dome_light
        )
    with timer.stage("direct_light"):
        sources = _solver_sources(plan, transport.direct, ff, patch_emission, external, sun_variance)
        solved_emission, incident, incident_variance, small = sources
    with timer.stage("solve"):
        rho, emission, channels = _patch_channels(patch_rho, solved_emission, incident)
        relit = relit_solve(rho, emission) if relit_solve is not None else None
        solution, moments, absorption = (
            relit
            if relit is not None
            else (
                solve_radiosity(ff, rho, emission, settings, visible_area(patches, ff), scene.source_path),
                None,
                None,
            )
        )
        patch_b = np.broadcast_to(solution.radiosity, (patches.count, 3)).copy()
        if small is not None:
            patch_b += np.where(small[:, None], patch_emission, 0.0)
    return _Solved(
        scene,
        settings,
        patches,
        ray_scene,
        ff,
        solution,
        patch_rho,
        patch_emission,
        patch_b,
        rho,
        channels,
        external,
        incident_variance,
        transport,
        moments,
        absorption,
    )


def _finish(s: _Solved, timer) -> BakeResult:
    """Sampling noise -> interpolation -> the result and its summary."""
    with timer.stage("noise"):
        sigma = noise.patch_noise(
            s.form_factors,
            s.solution.radiosity,
            s.solver_rho,
            s.scene.dome_radiance,
            s.incident_variance,
            s.ray_scene.device,
            s.moments,
        )
        sigma = np.broadcast_to(sigma, (s.patches.count, 3)).copy()
        plain = clusters.plain_patches(s.patches)
        face_sigma = noise.face_noise(
            s.patches.face[plain],
            s.patches.area[plain],
            s.form_factors.covered[plain],
            sigma[plain],
            s.scene.face_count,
        )
        if (
            s.patches.clusters is not None
        ):  # a clustered face reads its cluster (a linear function of it and its neighbours)
            clustered_faces = np.flatnonzero(s.patches.clusters.face_patch >= 0)
            front = s.patches.clusters.face_patch[clustered_faces]
            face_sigma[clustered_faces] = sigma[front]
            # A doubleSided one the mean of its two sides, independent estimates: sqrt(s_f^2 + s_b^2) / 2.
            back = s.patches.twin[front]
            two = back >= 0
            face_sigma[clustered_faces[two]] = 0.5 * np.hypot(sigma[front[two]], sigma[back[two]])
    with timer.stage("interpolate"):
        if s.transport.vertex_stencil is None and s.patches.clusters is None:
            s.transport.vertex_stencil = vertex_stencil(s.patches.corners, s.patches.vertices)
        faces, vertices, points, sides = _smooth_values(
            s.scene,
            s.patches,
            s.form_factors,
            s.patch_radiosity,
            s.patch_emission,
            s.transport.vertex_stencil,
            s.settings.cluster_cone_deg,
            s.settings.crease_angle_deg,
        )
    result = BakeResult(
        s.scene,
        s.patches,
        s.form_factors,
        s.solution,
        s.settings,
        s.patch_radiosity,
        faces,
        vertices,
        points,
        display_scale(s.patch_radiosity, s.patch_emission, s.patches.area),
        s.ray_scene,
        external_incident=s.external_incident,
        patch_rho=s.patch_rho,
        patch_emission=s.patch_emission,
        patch_noise=sigma,
        face_noise=face_sigma,
        timings_s=timer.timings_s,
        side_values=sides,
    )
    result.summary = summarize(result, s.channels, s.absorption)
    return result


def _face_clusters(scene, settings, patch_size, refinement=None):
    """(F,) cluster of each face for the bake at ``refinement`` (clusters.final_face_clusters), or None."""
    return _clusters_and_plain_refinement(scene, settings, patch_size, refinement)[0]


def _clusters_and_plain_refinement(scene, settings, patch_size, refinement):
    """(the faces' clusters or None, the refinement left for the plain patches) of the bake at ``refinement``:
    a clustered face's factor shrinks its cluster, not its triangles (clusters.final_face_clusters)."""
    if settings.cluster_cone_deg is None or settings.form_factors == "analytic":
        return None, refinement
    face_cluster, _, plain = clusters.final_face_clusters(
        scene, patch_size, settings.cluster_cone_deg, refinement, settings.device
    )
    return (face_cluster if (face_cluster >= 0).any() else None), plain


def _make_patches(scene, settings, patch_size, refinement):
    """(Patches, rho, emission): neighbouring small faces clustered (warprad.clusters), the rest by warprad.patches."""
    if settings.cluster_cone_deg is not None and settings.form_factors != "analytic":
        made = clusters.make_clustered_patches(
            scene,
            patch_size,
            settings.cluster_cone_deg,
            settings.crease_angle_deg,
            refinement,
            settings.device,
            settings.merge_coplanar_rays,
        )
        if made is not None:
            return made
    patches = make_patches(scene, patch_size, settings.crease_angle_deg, refinement)
    return (patches, *patch_materials(scene, patches))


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


BLEND_CHUNK = 1 << 18  # points per chunk of the clustered points' blend with the plain votes


def _smooth_values(scene, patches, ff, patch_b, patch_emission, stencil=None, cone_deg=None, crease_angle_deg=30.0):
    """Face values (buried parts keep B = E: they receive nothing), patch-vertex and scene-point values, and
    each side's values of doubleSided clustered faces and their points (BakeResult.side_values) or None.

    Clustered faces and their points take the clusters' linear reconstruction (clusters.source_values).
    """
    covered = ff.covered[:, None]
    if patches.clusters is not None:
        mixed = (1 - covered) * patch_b + covered * patch_emission
        return _clustered_smooth_values(scene, patches, mixed, patch_b, cone_deg, crease_angle_deg)
    faces = face_values(
        patches.face, patches.area, (1 - covered) * patch_b + covered * patch_emission, scene.face_count
    )
    vertices = vertex_radiosity(patches.corners, patches.vertices, patch_b, stencil)
    return faces, vertices, source_point_values(*vertex_point_pairs(patches), vertices, len(scene.points)), None


def _clustered_smooth_values(scene, patches, mixed, patch_b, cone_deg=None, crease_angle_deg=30.0):
    plain = clusters.plain_patches(patches)
    faces = face_values(patches.face[plain], patches.area[plain], mixed[plain], scene.face_count)
    if len(plain):
        vertices = vertex_radiosity(patches.corners[plain], patches.vertices, patch_b[plain])
    else:  # every patch a cluster
        vertices = np.zeros((len(patches.vertices), patch_b.shape[1]))
    used = np.zeros(len(patches.vertices), dtype=bool)
    used[patches.corners[plain]] = True
    plain_vertex, plain_point = vertex_point_pairs(patches, used)
    plain_points = source_point_values(plain_vertex, plain_point, vertices, len(scene.points))
    # The gradient's neighbours are those the clustering itself would join: the bake's cone.
    cone = clusters.CONE_DEG if cone_deg is None else cone_deg
    # Faces read the mixed values (channels 0-2), points the radiosity (3-5).
    twin = clusters.cluster_twins(patches)
    two_sided = bool((twin >= 0).any())
    cluster_faces, cluster_points, weight, *sides = clusters.source_values(
        scene,
        patches,
        np.concatenate([mixed, patch_b], axis=1),
        cone,
        slice(0, 3),
        slice(3, 6),
        sides=two_sided,
        crease_angle_deg=crease_angle_deg,
    )
    clustered = patches.clusters.face_patch >= 0
    faces[clustered] = cluster_faces[clustered]
    # A point on both takes the mean of the plain vertices on it (or on its smooth copies) and the clusters'
    # value, one vote each.
    canon = scene.smooth_point_copies(crease_angle_deg)
    near = np.flatnonzero(weight > 0)
    near_at = near if canon is None else canon[near]  # their rows in _coincident_votes' tables

    def blend(base, votes, cluster_value):
        """``base`` with the points near clusters the mean of the plain ``votes`` and the cluster's one."""
        value, count = votes
        out = base.copy()
        for start in range(0, len(near), BLEND_CHUNK):  # in chunks: a dense mesh's (P, 3) temporaries stay small
            rows, at = near[start : start + BLEND_CHUNK], near_at[start : start + BLEND_CHUNK]
            votes_at = count[at, None]
            out[rows] = (value[at] * votes_at + cluster_value[rows]) / (votes_at + 1)
        return out

    plain_votes = _coincident_votes(canon, plain_vertex, plain_point, vertices, len(scene.points))
    points = blend(plain_points, plain_votes, cluster_points)
    del plain_votes
    on_point = patches.vertex_source_point >= 0
    vertices[~used & on_point] = points[patches.vertex_source_point[~used & on_point]]
    if not two_sided:
        return faces, vertices, points, None
    face_sides, cluster_sides = sides[0]
    back = (patches.twin >= 0) & (patches.twin < np.arange(patches.count))  # back sides, plain or cluster
    point_sides = np.empty((2, *points.shape))
    for side, of_side in enumerate((~back[plain], back[plain])):
        # Points: as above, with the plain patches of this side only (a front is not averaged with its back).
        side_used = np.zeros(len(patches.vertices), dtype=bool)
        side_used[patches.corners[plain[of_side]]] = True
        side_vertex, side_point = vertex_point_pairs(patches, side_used)
        side_points = source_point_values(side_vertex, side_point, vertices, len(points))
        count = np.bincount(side_point, minlength=len(points))
        point_sides[side] = blend(
            np.where(count[:, None] > 0, side_points, points),
            _coincident_votes(canon, side_vertex, side_point, vertices, len(points)),
            cluster_sides[side],
        )
        # Plain faces: each side's patches (a single-sided face's one value on both).
        chosen = plain[of_side]
        side_faces = face_values(patches.face[chosen], patches.area[chosen], mixed[chosen], scene.face_count)
        has = np.bincount(patches.face[chosen], minlength=scene.face_count) > 0
        face_sides[side][~clustered] = np.where(has[:, None], side_faces, faces)[~clustered]
    # A cluster patch's own vertices (its largest member's corners) read its side's point values.
    on_back = np.zeros(len(patches.vertices), dtype=bool)
    on_back[patches.corners[back]] = True
    write = ~used & on_point & on_back
    vertices[write] = point_sides[1][patches.vertex_source_point[write]]
    return faces, vertices, points, (face_sides, point_sides)


def _coincident_votes(canon, vertex, point, vertex_values, point_count):
    """((point_count, c) mean, (point_count,) count) of the plain patch vertices on each scene point, from the
    (vertex, point) pairs, or with ``canon`` (Scene.smooth_point_copies) on each point's lowest smooth copy, over
    all its copies (each vertex once); None: each point alone. Where clusters meet, a point reads what the one
    point of a mesh sharing its points would."""
    if canon is not None:
        point = canon[point]
        _, first = np.unique(np.column_stack([vertex, point]), axis=0, return_index=True)
        first.sort()  # the pairs' own order, each (vertex, lowest copy) once
        vertex, point = vertex[first], point[first]
    return source_point_values(vertex, point, vertex_values, point_count), np.bincount(point, minlength=point_count)


def _patch_channels(rho, emission, external=None):
    """The solver's rho and E (+ rho x light from outside); one channel when all is grey."""
    if external is not None:
        emission = emission + rho * external
    grey = np.all(rho == rho[:, :1]) and np.all(emission == emission[:, :1])
    return (rho[:, :1], emission[:, :1], 1) if grey else (rho, emission, 3)
