"""What a bake reports: the display scale, the energy balance, error bounds and the summary, printed."""

import sys

import numpy as np

from . import noise
from .result import BakeResult, visible_area
from .sparse import form_factor_product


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
        absorption = form_factor_product(ff, 1.0 - rho, result.ray_scene.device)
    absorbed = float((leaving * absorption).sum())
    escaped = float((leaving * ff.escaped[:, None]).sum())
    buried = np.pi * (p.area[:, None] - visible) * result.patch_emission  # emitted where nothing can see it
    blocked = float((leaving * ff.blocked[:, None]).sum() + buried.sum())
    dropped = (
        float((leaving * ff.dropped[:, None]).sum()) if ff.dropped is not None else 0.0
    )  # below the link threshold
    external = 0.0
    if result.external_incident is not None:  # sky and sun: what arrives, and what of it is absorbed at once
        external = float(np.pi * (p.area[:, None] * result.external_incident).sum())
        absorbed += float(np.pi * (p.area[:, None] * (1.0 - rho) * result.external_incident).sum())
    source = emitted + external
    imbalance = (source - absorbed - escaped - blocked - dropped) / source if source > 0 else 0.0
    return {
        "emitted": emitted,
        "external": external,
        "absorbed": absorbed,
        "escaped": escaped,
        "blocked": blocked,
        "dropped": dropped,
        "relative_imbalance": imbalance,
    }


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
    noise_median, noise_max = noise.relative_face_noise(
        result.face_noise, result.face_radiosity, emitting, 1.0 / result.display_scale
    )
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
        line += ", the cached refinement reused" + (
            f" ({changed} faces would be judged differently under this light)" if changed else ""
        )
    return line


def print_summary(result: BakeResult, stream=sys.stdout, output_timings_s=None):
    """The summary as the command line prints it; ``output_timings_s`` (from ``result.write``) joins the bake's
    times."""
    s, e = result.summary, result.summary["energy"]
    timings_s = {**result.timings_s, **(output_timings_s or {})}
    lines = [
        f"patches            {s['patches']} (from {s['faces']} faces in {s['meshes']} meshes, patch size "
        f"{s['patch_size']:.4g}, "
        f"{s.get('refined_faces', 0)} faces refined"
        + (f", down to 1/{s['refine_max_factor']}" if s.get("refine_max_factor", 1) > 1 else "")
        + ")",
        f"form-factor links  {s['form_factor_links']} ({s['form_factor_links'] / max(s['patches'], 1):.1f} per patch)"
        + (
            f", links below the threshold dropped: |dB|/max B <= {s['link_threshold_error_bound']:.2e}"
            if s["link_threshold_error_bound"]
            else ""
        )
        + (f", {s['analytic_rows']} rows analytic" if s["analytic_rows"] else ""),
        f"rays cast          {s['rays_cast']}",
        f"solver             {s['solver_iterations']} {s['solver']} sweeps, {s['channels']} channel(s), relative "
        "residual "
        f"{s['solver_relative_residual']:.2e}, error bound {s['solver_relative_error_bound']:.2e}",
        f"sampling noise     face standard error {100 * s['face_noise_relative_median']:.2g} % median, "
        f"{100 * s['face_noise_relative_max']:.2g} % max (independent-ray estimate: an upper one for the default "
        "Sobol rays; faces below 1 % of white against 1 % of white)",
        f"energy balance     emitted {e['emitted']:.4g}"
        + (f" + sky/sun {e['external']:.4g}" if e["external"] else "")
        + f" = absorbed {e['absorbed']:.4g} + escaped {e['escaped']:.4g} "
        f"+ blocked {e['blocked']:.4g}"
        + (f" + dropped links {e['dropped']:.4g}" if e["dropped"] else "")
        + f" (imbalance {100 * e['relative_imbalance']:+.3f} %)",
        "time per stage     " + ", ".join(f"{k} {v:.2f}s" for k, v in timings_s.items()),
    ]
    if "transport_cache" in s:  # warprad.transport_cache
        lines.insert(-1, "transport cache    " + cache_line(s["transport_cache"]))
    print("\n".join(lines), file=stream)
