"""``python -m warprad [STAGE]``: bake a stage, write the layer and the preview."""

import argparse
import os
import signal
import sys
from collections import Counter
from importlib import resources
from pathlib import Path

from .errors import WarpradError
from .settings import FORM_FACTOR_METHODS, SAMPLERS, SOLVER_METHODS, SOLVER_PRECISIONS, BakeSettings

# The bundled Cornell box ships as package data, so an installed warprad bakes it with no argument.
DEFAULT_STAGE = Path(str(resources.files("warprad") / "data" / "cornell_box.usda"))


def build_parser() -> argparse.ArgumentParser:
    d = BakeSettings()
    p = argparse.ArgumentParser(
        prog="python -m warprad",
        description="Bake radiosity (diffuse global illumination) into a USD stage as primvars in a new layer.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument(
        "stage",
        nargs="?",
        help="input stage (.usd/.usda/.usdc); default: the bundled Cornell box, "
        "written to ./cornell_box.radiosity.usda and .png",
    )
    p.add_argument("-o", "--output", help="output layer; default STEM.radiosity.usda beside the input")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--preview", help="PNG preview path; default: the output path with .png")
    g.add_argument("--no-preview", action="store_true", help="do not render the PNG preview")
    q = p.add_argument_group("quality (defaults meet the documented 1 %% accuracy)")
    q.add_argument(
        "--patch-size", type=float, default=None, help="longest patch edge in stage units (overrides --patch-size-rel)"
    )
    q.add_argument(
        "--patch-size-rel",
        type=float,
        default=d.patch_size_rel,
        help="longest patch edge as a fraction of the scene's bounding-box diagonal",
    )
    q.add_argument(
        "--rays-per-patch",
        type=int,
        default=d.rays_per_patch,
        help="cosine-distributed rays per patch for the form factors; error falls roughly as 1/rays",
    )
    q.add_argument(
        "--form-factors",
        choices=FORM_FACTOR_METHODS,
        default=d.form_factors,
        help="analytic: exact contour-integral factors for the rows the rays show unoccluded (O(n^2); "
        "for view-factor matrices)",
    )
    q.add_argument(
        "--sampler",
        choices=SAMPLERS,
        default=d.sampler,
        help="ray samples: scrambled Sobol pairs (default), a rotated Kronecker sequence, or independent random rays",
    )
    q.add_argument(
        "--emitter-samples",
        type=int,
        default=None,
        help="shadow rays per patch to small emitters for direct light (default rays-per-patch / 2; 0: off)",
    )
    q.add_argument(
        "--refine-threshold",
        type=float,
        default=d.refine_threshold,
        help="refine faces where neighbouring patches differ by more than this fraction of the display level "
        "(a pilot bake at an eighth of the rays finds them)",
    )
    q.add_argument("--no-refine", action="store_true", help="no adaptive refinement (and no pilot bake)")
    q.add_argument(
        "--refine-depth",
        type=int,
        default=d.refine_depth,
        help="further pilots that split refined clusters of small faces again, down to single faces "
        "(0: one refinement pass; faster, contact shadows on dense meshes blurred)",
    )
    q.add_argument(
        "--link-threshold",
        type=float,
        default=None,
        help="drop form-factor links below this F to save memory; the bound on the change of B is printed",
    )
    q.add_argument(
        "--dome-rays-per-patch",
        type=int,
        default=d.dome_rays_per_patch,
        help="rays per patch of each textured dome light's sky pass (half cosine, half drawn from the map)",
    )
    q.add_argument(
        "--tolerance",
        type=float,
        default=d.tolerance,
        help="Gauss-Seidel stops when max|residual| / max|emission| is below this",
    )
    q.add_argument(
        "--max-iterations",
        type=int,
        default=d.max_iterations,
        help="Gauss-Seidel sweeps before giving up with an error",
    )
    q.add_argument(
        "--solver",
        choices=SOLVER_METHODS,
        default=d.solver,
        help="iteration: Gauss-Seidel (rows in order), SOR (Gauss-Seidel over-relaxed by --sor-omega) or Jacobi",
    )
    q.add_argument(
        "--sor-omega", type=float, default=d.sor_omega, help="over-relaxation factor for --solver sor, in (0, 2)"
    )
    q.add_argument(
        "--no-coarse-correction",
        action="store_true",
        help="disable the uniform-mode correction that keeps rho -> 1 scenes fast",
    )
    q.add_argument(
        "--solver-precision",
        choices=SOLVER_PRECISIONS,
        default=d.solver_precision,
        help="solver arithmetic; float32 cannot reach tight tolerances as rho -> 1 (kept to show it)",
    )
    q.add_argument(
        "--seed", type=int, default=d.seed, help="random rotation of the ray sequence; same seed, same result"
    )
    q.add_argument(
        "--crease-angle",
        type=float,
        default=d.crease_angle_deg,
        help="degrees; faces meeting at a sharper angle are not smoothed together in displayColor",
    )
    q.add_argument(
        "--cluster-cone",
        type=float,
        default=d.cluster_cone_deg,
        help="degrees; neighbouring faces smaller than the patch size, normals within this cone, share a patch",
    )
    q.add_argument("--no-clusters", action="store_true", help="one patch per source triangle where faces are small")
    q.add_argument(
        "--no-ray-merge",
        action="store_true",
        help="trace clusters through their source triangles, not a triangulation of a coplanar cluster's union",
    )
    p.add_argument(
        "--max-texture-megapixels",
        type=float,
        default=d.max_texture_megapixels,
        help="texture images larger than this are not read (a warning; the input's value is used), "
        "unless they hold a MIP level within it",
    )
    p.add_argument("--time", type=float, default=None, help="USD time code to read (default: the default time)")
    p.add_argument(
        "--refined-mesh",
        action="store_true",
        help="also write the patch mesh under /WarpradRefined and hide the source meshes in the layer",
    )
    p.add_argument(
        "--export-form-factors",
        metavar="FILE.npz",
        help="also write the sparse patch form factors, patch areas and patch -> face map (numpy .npz); "
        "traced even where nothing emits",
    )
    p.add_argument(
        "--trace-without-light",
        action="store_true",
        help="trace the form factors of a stage where nothing emits (it bakes black without rays otherwise)",
    )
    p.add_argument("--resolution", type=int, default=512, help="preview width in pixels")
    p.add_argument(
        "--cache",
        metavar="DIR",
        help="transport cache folder: a bake of the same geometry and ray settings only re-solves with the "
        "stage's current light and colour; otherwise it traces and stores what the rays found "
        "(docs/relight-cache.md)",
    )
    p.add_argument(
        "--cache-max-gb",
        type=float,
        default=None,
        help="with --cache: remove the least recently used entries beyond this many GB (default: keep all)",
    )
    p.add_argument("--device", default=d.device, help="Warp device for the kernels, e.g. cpu or cuda:0")
    p.add_argument(
        "--max-memory",
        type=float,
        default=None,
        metavar="GB",
        help="refuse, before allocating, a bake estimated to need more memory than this (GB, 1e9 bytes); "
        "default: 80 %% of the memory available when the bake starts",
    )
    p.add_argument(
        "--strict",
        action="store_true",
        help="make USD composition problems (missing references, payloads, sublayers, assets) errors, not warnings",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress or summary")
    p.add_argument(
        "--precompile",
        action="store_true",
        help="compile every kernel into Warp's kernel cache (WARP_CACHE_PATH) and exit, e.g. when building a "
        "container image, so that the first bake does not wait for the compiler",
    )
    return p


def _settings(args) -> BakeSettings:
    """The bake's settings from the flags (BakeSettings checks them) after the CLI's own (--resolution)."""
    if args.resolution < 1:
        raise WarpradError(None, "--resolution must be >= 1")
    if args.cache_max_gb is not None and not args.cache_max_gb > 0:
        raise WarpradError(None, "--cache-max-gb must be > 0")
    return BakeSettings(
        patch_size_rel=args.patch_size_rel,
        patch_size=args.patch_size,
        rays_per_patch=args.rays_per_patch,
        sampler=args.sampler,
        form_factors=args.form_factors,
        emitter_samples_per_patch=args.emitter_samples,
        link_threshold=args.link_threshold,
        refine_threshold=None if args.no_refine else args.refine_threshold,
        refine_depth=args.refine_depth,
        tolerance=args.tolerance,
        max_iterations=args.max_iterations,
        seed=args.seed,
        time=args.time,
        crease_angle_deg=args.crease_angle,
        cluster_cone_deg=None if args.no_clusters else args.cluster_cone,
        merge_coplanar_rays=not args.no_ray_merge,
        device=args.device,
        solver=args.solver,
        sor_omega=args.sor_omega,
        coarse_correction=not args.no_coarse_correction,
        solver_precision=args.solver_precision,
        max_memory_gb=args.max_memory,
        strict=args.strict,
        trace_without_light=args.trace_without_light or args.export_form_factors is not None,
        max_texture_megapixels=args.max_texture_megapixels,
        dome_rays_per_patch=args.dome_rays_per_patch,
    )


def _paths(args):
    if args.stage is None:
        stage = DEFAULT_STAGE
        output = Path(args.output) if args.output else Path.cwd() / "cornell_box.radiosity.usda"
    else:
        stage = Path(args.stage)
        output = Path(args.output) if args.output else stage.with_name(f"{stage.stem}.radiosity.usda")
    preview = None if args.no_preview else Path(args.preview) if args.preview else output.with_suffix(".png")
    return stage, output, preview


def _precompile(device: str, quiet: bool) -> int:
    import time

    import warp as wp

    from .pipeline import load_kernels
    from .warp_setup import init_warp

    start = time.perf_counter()
    load_kernels(init_warp(device), analytic=True)
    if not quiet:
        print(
            f"warprad: kernels for {device} ready in {wp.config.kernel_cache_dir} ({time.perf_counter() - start:.1f} s)"
        )
    return 0


class _Progress:
    def __init__(self, stream):
        self.stream, self.tty, self.last = stream, stream.isatty(), -1

    def __call__(self, stage, fraction):
        percent = int(100 * fraction)
        if self.tty:
            self.stream.write(f"\r{stage}: {percent:3d} %" + ("\n" if fraction >= 1 else ""))
        elif percent // 25 != self.last // 25 or fraction >= 1:
            self.stream.write(f"{stage}: {percent} %\n")
        self.last = percent
        self.stream.flush()


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised in the main thread like Ctrl-C, so that the same clean-up runs."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise_terminated(signum, frame):
    raise Terminated(signum)


def _install_signal_handlers() -> dict:
    """SIGTERM and SIGHUP raise :class:`Terminated` (unless ignored, as under nohup); returns the old handlers."""
    previous = {}
    for name in ("SIGTERM", "SIGHUP"):
        signum = getattr(signal, name, None)
        if signum is None or signal.getsignal(signum) == signal.SIG_IGN:
            continue
        previous[signum] = signal.signal(signum, _raise_terminated)
    return previous


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    previous = _install_signal_handlers()
    try:
        return _run(args)
    except WarpradError as exc:
        print(f"warprad: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:  # outputs not yet renamed into place are removed on the way here
        signum = getattr(exc, "signum", signal.SIGINT)
        written = "the outputs were written" if getattr(exc, "outputs_written", False) else "nothing was written"
        print(f"warprad: interrupted ({signal.Signals(signum).name}); {written}", file=sys.stderr)
        return 128 + signum
    except Exception as exc:  # an unforeseen failure still gets one line, unless debugging
        if os.environ.get("WARPRAD_DEBUG"):
            raise
        print(
            f"warprad: internal error: {type(exc).__name__}: {exc} (set WARPRAD_DEBUG=1 for a traceback)",
            file=sys.stderr,
        )
        return 1
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def _run(args) -> int:
    from .pipeline import bake
    from .report import print_summary
    from .usd_out import output_targets

    settings = _settings(args)
    if args.precompile:
        return _precompile(settings.device, args.quiet)
    stage, output, preview = _paths(args)
    output_targets(output, preview, args.export_form_factors, stage)  # refused now, not after the bake
    progress = None if args.quiet else _Progress(sys.stderr)
    result = bake(stage, settings, progress=progress, cache=args.cache, cache_max_gb=args.cache_max_gb)
    for warning in distinct_warnings(result.scene.warnings):
        print(f"warprad: warning: {stage}: {warning}", file=sys.stderr)
    output_timings_s = result.write(
        output,
        preview,
        refined_mesh=args.refined_mesh,
        resolution=args.resolution,
        form_factors_path=args.export_form_factors,
    )
    if not args.quiet:
        print_summary(result, output_timings_s=output_timings_s)
        written = [str(p) for p in (output, preview, args.export_form_factors) if p]
        print(f"wrote              {', '.join(written)}")
    return 0


def distinct_warnings(warnings) -> list[str]:
    """Each distinct warning once, in the order first met, with how often it came where more than once (the
    instances of one prototype each warn of the same prim)."""
    return [warning if count == 1 else f"{warning} ({count} times)" for warning, count in Counter(warnings).items()]
