"""Warm bake vs transport-cache relight, side by side (issue 16).

    python -m benchmarks.relight [--repeats N] [--big-patch-size 11] [--big-repeats N] [--dense-mm 10] [--device cpu]

For each scene (the bundled Cornell box at its default patches, the same box
at a small patch size, ~100 k patches, and the box in ~N mm quads, whose small
faces form clusters: tools/make_cornell_dense.py, docs/dense-meshes.md): the median of N warm bakes without a
cache, the cache-making bake (a miss: it traces and stores), then the median of
N relights that each change the light's emission (a hit: no rays, the solve
from stored iterates) and N that change a wall's albedo (a hit that runs the
solve). Stage timings of the last relight show where its time goes. Times are
wall-clock seconds of ``warprad.bake`` (the layer is not written).
"""

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from warprad.pipeline import bake

BOX = Path(__file__).resolve().parents[1] / "warprad" / "data" / "cornell_box.usda"
LIGHT = (
    'over "CornellBox" {{\n over "Materials" {{\n over "Light" {{\n over "PreviewSurface" {{\n'
    " color3f inputs:emissiveColor = ({r}, {g}, {b})\n}}\n}}\n}}\n}}\n"
)
ALBEDO = (
    'over "CornellBox" {{\n over "Materials" {{\n over "Red" {{\n over "PreviewSurface" {{\n'
    " color3f inputs:diffuseColor = ({r}, 0.1, 0.1)\n}}\n}}\n}}\n}}\n"
)


def _variant(folder: Path, name: str, body: str, stage: Path = BOX) -> Path:
    path = folder / f"{name}.usda"
    path.write_text(f"#usda 1.0\n(\n    subLayers = [@{stage.as_posix()}@]\n)\n\n{body}")
    return path


def _timed(fn):
    start = time.perf_counter()
    result = fn()
    return time.perf_counter() - start, result


def run_scene(label, settings, repeats, folder: Path, stage: Path = BOX):
    name = label.replace(" ", "_")
    cache = folder / f"cache-{name}"
    bakes = [_timed(lambda: bake(stage, **settings)) for _ in range(repeats)]
    patches = bakes[-1][1].patches.count
    store_s, _ = _timed(lambda: bake(stage, cache=cache, **settings))
    lights = [
        _variant(folder, f"{name}-light{k}", LIGHT.format(r=17, g=12 - k, b=4 + k), stage) for k in range(repeats)
    ]
    relights = [_timed(lambda s=s: bake(s, cache=cache, **settings)) for s in lights]
    albedos = [_variant(folder, f"{name}-albedo{k}", ALBEDO.format(r=0.5 + 0.05 * k), stage) for k in range(repeats)]
    recolours = [_timed(lambda s=s: bake(s, cache=cache, **settings)) for s in albedos]
    for _, r in relights + recolours:
        assert r.summary["transport_cache"]["hit"], r.summary["transport_cache"]
    bake_s = statistics.median(t for t, _ in bakes)
    light_s = statistics.median(t for t, _ in relights)
    albedo_s = statistics.median(t for t, _ in recolours)
    last = relights[-1][1]
    return {
        "scene": label,
        "faces": bakes[-1][1].scene.face_count,
        "clusters": 0 if last.patches.clusters is None else last.patches.count - last.patches.clusters.first_cluster,
        "patches": patches,
        "links": last.form_factors.nnz,
        "bake_s": bake_s,
        "store_s": store_s,
        "relight_s": light_s,
        "albedo_s": albedo_s,
        "stages": last.timings_s,
        "entry_mb": sum(p.stat().st_size for p in cache.glob("*.wrtc")) / 1e6,
    }


def _dense_box(folder, size_mm: float) -> Path | None:
    """The box's faces cut into ~size_mm mm quads (tools/make_cornell_dense.py); None (a note printed)
    without the shared Cornell data the tool reads."""
    import sys

    root = Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(root / "tools"))
    from make_cornell_dense import DATA, write

    if not Path(DATA).exists():
        print(f"dense box skipped: {DATA} is missing")
        return None
    stage = Path(folder) / "dense.usda"
    write(stage, size_mm=size_mm, data_path=DATA)
    return stage


def relight_rows(repeats=3, big_patch_size=11.0, big_repeats=None, dense_mm=10.0, device="cpu") -> list[dict]:
    """One row per scene (run_scene): the bundled box, the box at ``big_patch_size`` mm (0: skipped) and
    the box in ``dense_mm`` mm quads (0: skipped), every bake warm."""
    base = {"device": device}
    bake(BOX, **base)  # kernels compiled or loaded: every bake below is warm
    scenes = [("bundled box", base, repeats)]
    if big_patch_size:
        big = dict(base, patch_size=big_patch_size)
        scenes.append((f"box at patch size {big_patch_size:g}", big, big_repeats or repeats))
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for label, settings, count in scenes:
            rows.append(run_scene(label, settings, count, Path(folder)))
        dense = _dense_box(folder, dense_mm) if dense_mm else None
        if dense is not None:
            rows.append(run_scene(f"box in {dense_mm:g} mm quads", base, repeats, Path(folder), dense))
    return rows


def print_rows(rows: list[dict]) -> None:
    print(
        f"  {'scene':<28} {'faces':>8} {'clusters':>8} {'patches':>8} {'links':>10} {'warm bake':>10} "
        f"{'cache miss':>11} {'relight light':>14} "
        f"{'speed-up':>9} {'relight albedo':>15} {'speed-up':>9} {'entry MB':>9}"
    )
    for r in rows:
        print(
            f"  {r['scene']:<28} {r['faces']:>8} {r['clusters']:>8} {r['patches']:>8} {r['links']:>10} "
            f"{r['bake_s']:>10.3f} {r['store_s']:>11.3f} "
            f"{r['relight_s']:>14.4f} {r['bake_s'] / r['relight_s']:>8.1f}x {r['albedo_s']:>15.4f} "
            f"{r['bake_s'] / r['albedo_s']:>8.1f}x {r['entry_mb']:>9.1f}"
        )
    for r in rows:
        print(
            f"  {r['scene']}: last light relight by stage: "
            + ", ".join(f"{k} {v * 1e3:.1f} ms" for k, v in r["stages"].items())
        )


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=3, help="bakes and relights per scene (medians)")
    parser.add_argument("--big-patch-size", type=float, default=11.0, help="patch size of the big box (mm); 0 skips it")
    parser.add_argument("--big-repeats", type=int, default=None, help="bakes of the big box (default --repeats)")
    parser.add_argument(
        "--dense-mm", type=float, default=10.0, help="quad size of the dense box (mm, clustered); 0 skips it"
    )
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args(argv)
    rows = relight_rows(args.repeats, args.big_patch_size, args.big_repeats, args.dense_mm, args.device)
    print(
        f"device {args.device}; medians of {args.repeats} (big box: {args.big_repeats or args.repeats}); "
        "seconds of warprad.bake"
    )
    print_rows(rows)


if __name__ == "__main__":
    main()
