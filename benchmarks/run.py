"""``python -m benchmarks``: speed against error, where the time goes, and peers.

Prints tables and writes ``bench_out/bench.json`` and ``bench_out/error_vs_time.png``.
All timings are wall-clock seconds on this machine, medians over seeds, taken
side by side in one run; errors are relative (|value / reference - 1|), RMS
over seeds. ``--quick`` runs a reduced sweep. ``--only relight`` runs benchmarks.relight's rows
(docs/relight-cache.md).
"""

import argparse
import functools
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import warprad
from benchmarks.links import link_storage, plot_link_storage, print_link_storage
from benchmarks.peers import cube_head_to_head, emitter_receiver_stage, pair_cases, run_peers, warprad_rows
from benchmarks.rays import ray_throughput
from benchmarks.relight import print_rows as print_relight_rows
from benchmarks.relight import relight_rows
from benchmarks.validation import MITSUBA_REFERENCE
from warprad.authoring import furnace_stage, glowing_wall_stage, sphere_light_stage
from warprad.cli import DEFAULT_STAGE as CORNELL

ROOT = Path(__file__).resolve().parent.parent
CORNELL_GRID = ROOT / "usd_scenes" / "cornell_grid.usda"


def build_cases(folder: Path) -> dict:
    """name -> (stage path, error function of a BakeResult)."""
    cases = {}
    for name, (receiver, emitter, reference) in pair_cases().items():  # the peers' polygons
        path = emitter_receiver_stage(folder / f"{name.replace(' ', '_')}.usda", receiver, emitter)
        cases[name] = (path, lambda r, reference=reference: abs(r.face_radiosity[0, 0] / (0.5 * reference) - 1))
    cases["power balance rho=0.9"] = (glowing_wall_stage(folder / "power.usda", 0.9), _power_error)
    furnace = furnace_stage(folder / "furnace_sweep.usda", 0.99)
    cases["white furnace rho=0.99 (worst face)"] = (
        furnace,
        lambda r: float(np.abs(r.face_radiosity / (1.0 / (1 - 0.99)) - 1).max()),
    )
    sphere, expected = sphere_light_stage(folder / "sphere.usda", 64, 32, 16)
    cases["sphere interior (worst face)"] = (sphere, lambda r, expected=expected: _worst_receiving_face(r, expected))
    if MITSUBA_REFERENCE.is_file() and CORNELL_GRID.is_file():
        cases["cornell vs mitsuba (rms)"] = (CORNELL_GRID, cornell_error)
    return cases


def _power_error(r):
    total = (r.patches.area[:, None] * r.patch_radiosity).sum() / 3
    return abs(total / (1.0 / (1 - 0.9)) - 1)  # the light face has area 1 and E = 1


def _worst_receiving_face(r, expected):
    receiving = r.scene.face_emission[:, 0] == 0
    return float(np.abs(r.face_radiosity[receiving, 0] / expected - 1).max())


def cornell_error(r):
    from benchmarks.validation import load_reference, relative_errors, rms_and_max

    return rms_and_max(relative_errors(r, load_reference(MITSUBA_REFERENCE))[1])[0]


def bake_seconds(result) -> float:
    return sum(v for k, v in result.timings_s.items() if k not in ("kernel_load", "write", "preview"))


# The Cornell grid and the sphere take seconds a bake: fewer points.
SLOW_CASES = ("cornell vs mitsuba (rms)", "sphere interior (worst face)")
# Knobs that only make sense for some cases ("name=value, knob" fixes name and sweeps knob).
CASE_KNOBS = {
    "cornell vs mitsuba (rms)": {
        "refine_threshold=None, rays_per_patch": [256, 512, 1024],
        "emitter_samples_per_patch=0, rays_per_patch": [512],
        "emitter_samples_per_patch": [128, 512],
    },
    "sphere interior (worst face)": {
        "emitter_samples_per_patch": [128, 512],
        "sampler=kronecker, emitter_samples_per_patch": [128],
    },
    "parallel squares": {"form_factors=analytic, patch_size_rel": [1 / 8, 1 / 24]},
    "perpendicular squares": {"form_factors=analytic, patch_size_rel": [1 / 8, 1 / 24]},
    "coaxial disks": {"form_factors=analytic, patch_size_rel": [1 / 8, 1 / 24]},
}


def knob_setting(knob: str, value) -> dict:
    """ "sampler=random, rays_per_patch" and 512 -> {"sampler": "random", "rays_per_patch": 512}."""
    *fixed, swept = knob.split(", ")
    setting = {swept: value}
    for item in fixed:
        name, text = item.split("=")
        setting[name] = None if text == "None" else int(text) if text.isdigit() else text
    return setting


def slow_values(values):
    """Every other value, and the default 512 rays wherever rays are swept."""
    return sorted(set(values[::2]) | ({512} & set(values)))


def sweep(cases, quick):
    knobs = {
        "rays_per_patch": [64, 256, 1024] if quick else [64, 128, 256, 512, 1024, 2048],
        "patch_size_rel": [1 / 8, 1 / 24] if quick else [1 / 8, 1 / 16, 1 / 24, 1 / 32],
        "sampler=random, rays_per_patch": [64, 256, 1024] if quick else [64, 128, 256, 512, 1024, 2048],
        "sampler=kronecker, rays_per_patch": [512],
        "tolerance": [1e-2, 1e-5] if quick else [1e-2, 1e-3, 1e-5, 1e-7],
    }
    seeds = range(2 if quick else 5)
    rows = []
    for case, (path, error_of) in cases.items():
        for knob, values in {**knobs, **CASE_KNOBS.get(case, {})}.items():
            if case in SLOW_CASES and knob in knobs and "rays_per_patch" not in knob:
                continue  # the slow cases sweep rays and their own knobs only
            for value in slow_values(values) if case in SLOW_CASES and knob in knobs else values:
                runs = [
                    warprad.bake(path, seed=s, **knob_setting(knob, value))
                    for s in (seeds if case not in SLOW_CASES else range(3))
                ]
                errors = [error_of(r) for r in runs]
                rows.append(
                    {
                        "case": case,
                        "knob": knob,
                        "value": value,
                        "time_s": float(np.median([bake_seconds(r) for r in runs])),
                        "error": float(np.sqrt(np.mean(np.square(errors)))),
                        "patches": runs[0].patches.count,
                        "reported_noise": float(np.median([r.summary["face_noise_relative_median"] for r in runs])),
                    }
                )
                print(
                    f"  {case:26s} {knob:44s} {value:<10.4g} {rows[-1]['time_s']:8.3f} s  error "
                    f"{100 * rows[-1]['error']:8.4f} %"
                    f"  (reported face noise, median {100 * rows[-1]['reported_noise']:.3f} %)",
                    flush=True,
                )
    return rows


@functools.cache
def mitsuba_convergence() -> tuple:
    """(seconds, RMS relative standard error per face and channel) of Mitsuba 3 (llvm_ad_rgb, one
    thread) on the Cornell grid, as its reference run recorded them (tools/mitsuba_reference.py)."""
    rows = json.loads(MITSUBA_REFERENCE.read_text())["convergence"]
    return tuple(sorted((r["wall_clock_s"], r["rel_stderr"]["rms"]) for r in rows))


def mitsuba_seconds(error: float) -> float:
    """Mitsuba's time to a per-face error, log-log between its recorded points; past them error ~ 1/sqrt(t)."""
    points = mitsuba_convergence()
    t, e = np.log([p[0] for p in points]), np.log([p[1] for p in points])
    if error < points[-1][1]:
        return float(np.exp(t[-1] + 2 * (e[-1] - np.log(error))))
    return float(np.exp(np.interp(-np.log(error), -e, t, left=np.nan)))


def against_mitsuba(rows) -> list:
    """warprad's Cornell rows beside the time Mitsuba needs for the same per-face error."""
    out = []
    for r in rows:
        if r["case"].startswith("cornell") and "rays_per_patch" in r["knob"]:
            m = mitsuba_seconds(r["error"])
            out.append({**r, "mitsuba_s": m, "speedup": m / r["time_s"]})
            print(
                f"  {r['knob']:44s} {r['value']:<6} warprad {r['time_s']:6.2f} s at {100 * r['error']:.2f} %   "
                f"Mitsuba {m:7.2f} s   {m / r['time_s']:5.1f}x"
            )
    return out


def stage_times():
    """Where the time goes on the bundled Cornell box, warm and with a cold kernel cache."""
    with tempfile.TemporaryDirectory() as folder:
        result = warprad.bake(CORNELL)
        result.write(Path(folder) / "c.usda", Path(folder) / "c.png")
        warm = dict(result.timings_s)
        code = (
            "import json, sys, warp; warp.config.kernel_cache_dir = sys.argv[1]; import warprad, time; t = "
            "time.perf_counter(); "
            "r = warprad.bake(sys.argv[2]); print(json.dumps(dict(r.timings_s, total_process=time.perf_counter() - t)))"
        )
        cold = json.loads(
            subprocess.run(
                [sys.executable, "-c", code, str(Path(folder) / "cache"), str(CORNELL)],
                capture_output=True,
                text=True,
                check=True,
            )
            .stdout.strip()
            .splitlines()[-1]
        )
    return {"warm": warm, "cold": cold, "patches": result.patches.count, "rays": result.form_factors.rays_cast}


def solver_comparison(folder: Path, quick):
    from warprad.pipeline import bake
    from warprad.settings import BakeSettings
    from warprad.solver import solve_progressive, solve_radiosity

    rows = []
    for rho in (0.5, 0.9, 0.99):
        base = bake(furnace_stage(folder / f"furnace_{rho}.usda", rho), patch_size_rel=1 / 8)
        ff, area = base.form_factors, base.patches.area
        r, e = np.full((ff.count, 1), rho), np.ones((ff.count, 1))
        exact = 1 / (1 - rho)
        methods = [
            ("gauss-seidel", {}),
            ("gauss-seidel + coarse", {"coarse_correction": True}),
            ("jacobi", {"solver": "jacobi"}),
            ("jacobi + coarse", {"solver": "jacobi", "coarse_correction": True}),
            ("sor 1.5", {"solver": "sor", "sor_omega": 1.5}),
        ]
        for name, options in methods:
            settings = BakeSettings(
                **{"tolerance": 1e-6, "max_iterations": 100000, "coarse_correction": False, **options}
            )
            start = time.perf_counter()
            s = solve_radiosity(ff, r, e, settings, area=area)
            rows.append(
                {
                    "rho": rho,
                    "method": name,
                    "iterations": s.iterations,
                    "time_s": time.perf_counter() - start,
                    "error": float(np.abs(s.radiosity / exact - 1).max()),
                }
            )
        start = time.perf_counter()
        s = solve_progressive(ff, r, e, area, 1e-6)
        rows.append(
            {
                "rho": rho,
                "method": "progressive (numpy)",
                "iterations": s.iterations,
                "time_s": time.perf_counter() - start,
                "error": float(np.abs(s.radiosity / exact - 1).max()),
            }
        )
    return rows


def print_peers(rows):
    for r in sorted(rows, key=lambda r: (r["case"], r["tool"])):
        extra = f"  ({r['rays']} rays)" if "rays" in r else ""
        print(
            f"  {r['case']:22s} {r['tool']:13s} {r['setting']:34s} {r['time_s']:8.3f} s  error {r['error']:.2e}{extra}"
        )
    cube = {(r["tool"], r["setting"]): r for r in rows if r["case"] == "cube 1536 patches"}
    ours, exact = cube.get(("warprad", "analytic")), cube.get(("pyviewfactor", "compute_viewfactor_matrix"))
    if ours and exact:
        print(
            f"  1536-patch cube: warprad analytic {ours['time_s']:.2f} s against pyviewfactor {exact['time_s']:.2f} s: "
            f"{exact['time_s'] / ours['time_s']:.1f}x, wall-level error {ours['abs_error']:.1e} / "
            f"{exact['abs_error']:.1e}"
        )


def peak_rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def scaling(quick):
    # VmHWM, not ru_maxrss: the latter inherits the parent's peak across fork.
    code = (
        "import json, sys, time, warprad; from benchmarks.run import peak_rss_mb; t = time.perf_counter(); r = "
        "warprad.bake(sys.argv[1], patch_size_rel=float(sys.argv[2])); "
        "print(json.dumps({'patches': r.patches.count, 'links': r.form_factors.nnz, 'time_s': time.perf_counter() - t, "
        "'bake_s': sum(v for k, v in r.timings_s.items() if k != 'kernel_load'), "
        "'peak_rss_mb': peak_rss_mb()}))"
    )
    rows = []
    for rel in [1 / 12, 1 / 40] if quick else [1 / 12, 1 / 40, 1 / 80, 1 / 120, 1 / 170]:
        proc = subprocess.run(
            [sys.executable, "-c", code, str(CORNELL), str(rel)], capture_output=True, text=True, check=True, cwd=ROOT
        )
        rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
        print(
            f"  {rows[-1]['patches']:8d} patches  {rows[-1]['bake_s']:8.2f} s  {rows[-1]['peak_rss_mb']:8.0f} MB",
            flush=True,
        )
    n = np.log([r["patches"] for r in rows])
    fit = {
        "time_exponent": float(np.polyfit(n, np.log([r["bake_s"] for r in rows]), 1)[0]),
        "memory_exponent": float(np.polyfit(n, np.log([r["peak_rss_mb"] for r in rows]), 1)[0]),
    }
    return rows, fit


def what_the_scene_needs(folder: Path):
    """What the grey channel and hemisphere casting save, and how much of F single-ray links hold."""
    from warprad.settings import BakeSettings
    from warprad.solver import solve_radiosity

    r = warprad.bake(furnace_stage(folder / "grey.usda", 0.9), patch_size_rel=1 / 16)
    times = {}
    for channels in (1, 3):
        start = time.perf_counter()
        solve_radiosity(
            r.form_factors,
            np.full((r.patches.count, channels), 0.9),
            np.ones((r.patches.count, channels)),
            BakeSettings(tolerance=1e-6),
            area=r.patches.area,
        )
        times[channels] = time.perf_counter() - start
    cornell = warprad.bake(CORNELL)
    p = cornell.patches
    centroid = p.vertices[p.corners].mean(axis=1)
    rng = np.random.default_rng(1)
    i, j = rng.integers(0, p.count, 200_000), rng.integers(0, p.count, 200_000)
    towards = centroid[j] - centroid[i]
    away = (np.einsum("ij,ij->i", p.normal[i], towards) <= 0) | (np.einsum("ij,ij->i", p.normal[j], -towards) <= 0)
    counts = np.round(cornell.form_factors.values * cornell.form_factors.rays_per_patch)
    needs = {
        "grey_solve_s": times[1],
        "rgb_solve_s": times[3],
        "pairs_facing_away_fraction": float(away.mean()),
        "patch_pairs": int(p.count) ** 2,
        "single_ray_links_fraction": float((counts == 1).mean()),
        "single_ray_links_row_mass_mean": float((cornell.form_factors.values * (counts == 1)).sum() / p.count),
    }
    return needs


def plot(rows, path):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("  (matplotlib not installed: no plot; pip install -e '.[bench]')")
        return
    cases = sorted({r["case"] for r in rows})
    fig, axes = plt.subplots(1, len(cases), figsize=(4.2 * len(cases), 3.8), squeeze=False)
    for ax, case in zip(axes[0], cases):
        for knob in sorted({r["knob"] for r in rows}):
            sel = [r for r in rows if r["case"] == case and r["knob"] == knob]
            ax.loglog(
                [r["time_s"] for r in sel], [max(r["error"], 1e-7) * 100 for r in sel], "o-", label=knob, markersize=3
            )
        ax.set_title(case, fontsize=9)
        ax.set_xlabel("bake time (s)")
        ax.set_ylabel("error (%)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a reduced sweep (a few minutes)")
    parser.add_argument("--out", type=Path, default=Path("bench_out"))
    parser.add_argument(
        "--only",
        nargs="*",
        default=None,
        help="sections: sweep stages rays peers cube solvers scaling needs links relight",
    )
    parser.add_argument(
        "--cases", nargs="*", default=None, help="sweep only the cases whose name contains one of these words"
    )
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    only = set(
        args.only or ["sweep", "stages", "rays", "peers", "cube", "solvers", "scaling", "needs", "links", "relight"]
    )
    report = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.python_version()}",
        "warprad": warprad.__version__,
    }
    print(f"warprad {warprad.__version__} benchmark on {report['machine']}")
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        if "sweep" in only:
            print("\nspeed against error (median bake time over seeds, RMS error)")
            cases = {k: v for k, v in build_cases(folder).items() if not args.cases or any(w in k for w in args.cases)}
            report["sweep"] = sweep(cases, args.quick)
            plot(report["sweep"], args.out / "error_vs_time.png")
            print("\nwarprad against Mitsuba 3 at equal per-face error (Cornell grid)")
            report["mitsuba"] = against_mitsuba(report["sweep"])
        if "stages" in only:
            print("\nwhere the time goes: bundled Cornell box at default settings")
            report["stages"] = stage_times()
            for mode in ("warm", "cold"):
                print(f"  {mode:5s} " + ", ".join(f"{k} {v:.2f}s" for k, v in report["stages"][mode].items()))
        if "rays" in only:
            print("\nray throughput, Mrays/s (same rays, same mesh; one core unless it says all cores)")
            report["rays"] = ray_throughput(args.quick)
            for k, v in report["rays"].items():
                print(f"  {k:22s} {v if isinstance(v, (int, str)) else f'{v:.2f}'}")
        if "peers" in only:
            print("\npeers on the form-factor cases (time s, relative error; cube: worst wall-level factor)")
            report["peers"] = warprad_rows(folder, args.quick) + run_peers(args.quick)
            print_peers(report["peers"])
        if "cube" in only:
            print("\nthe 1536-patch cube, warprad analytic against pyviewfactor, timed in turn (rounds)")
            report["cube_head_to_head"] = head = cube_head_to_head(
                folder, 8 if args.quick else 16, 2 if args.quick else 5
            )
            if head:
                print(
                    f"  warprad {', '.join(f'{t:.2f}' for t in head['warprad_s'])} s, pyviewfactor "
                    f"{', '.join(f'{t:.1f}' for t in head['pyviewfactor_s'])} s: {head['ratio_median']:.1f}x "
                    f"(rounds {head['ratio_min']:.1f}-{head['ratio_max']:.1f}x)"
                )
        if "solvers" in only:
            print("\nsolvers on the closed furnace box (tolerance 1e-6): sweeps, time, max error against E / (1 - rho)")
            report["solvers"] = solver_comparison(folder, args.quick)
            for r in report["solvers"]:
                print(
                    f"  rho {r['rho']:<5} {r['method']:22s} {r['iterations']:7d} it  {r['time_s']:8.3f} s  error "
                    f"{r['error']:.2e}"
                )
        if "scaling" in only:
            print("\nscaling on the Cornell box (512 rays per patch)")
            report["scaling"], report["scaling_fit"] = scaling(args.quick)
            print(
                f"  time ~ patches^{report['scaling_fit']['time_exponent']:.2f}, peak memory ~ "
                f"patches^{report['scaling_fit']['memory_exponent']:.2f}"
            )
        if "needs" in only:
            print("\nmodel only what the scene needs")
            report["needs"] = what_the_scene_needs(folder)
            for k, v in report["needs"].items():
                print(f"  {k:34s} {v:.4g}")
        if "links" in only and MITSUBA_REFERENCE.is_file():
            print(
                "\nlink storage against error on the Cornell grid (seeds 0-2; clusters and the cut from the 512-ray "
                "bakes)"
            )
            from benchmarks.validation import load_reference

            report["links"] = link_storage(
                CORNELL_GRID,
                load_reference(MITSUBA_REFERENCE),
                seeds=(0, 1) if args.quick else (0, 1, 2),
                quick=args.quick,
            )
            print_link_storage(report["links"])
            plot_link_storage(report["links"], args.out / "links_vs_error.png")
        if "relight" in only:
            print("\nrelight from the transport cache against a warm bake (medians; seconds of warprad.bake)")
            # --quick skips the ~100 k-patch box (about a minute a bake here) and the dense box.
            report["relight"] = relight_rows(
                repeats=3, big_patch_size=0 if args.quick else 11.0, big_repeats=1, dense_mm=0 if args.quick else 10.0
            )
            print_relight_rows(report["relight"])
    (args.out / "bench.json").write_text(json.dumps(report, indent=1))
    plots = [
        name for name, section in (("error_vs_time.png", "sweep"), ("links_vs_error.png", "links")) if section in only
    ]
    print(f"\nwrote {args.out / 'bench.json'}" + "".join(f" and {args.out / name}" for name in plots))


if __name__ == "__main__":
    main()
