"""The form-factor rays alone, traced through the merged ray surface and through the source triangles.

Usage: python -m benchmarks.ray_surface [--size-mm 3] [--repeat 5]

Writes the dense Cornell box (tools/make_cornell_dense.py, ~SIZE mm quads) and the 8 x 8-grid box into a
temporary folder, makes each one's unrefined clustered patches twice (``merge_coplanar_rays`` True and
False: the same patches, two ray surfaces) and, in one process, alternating, builds the RayScene (the BVH)
and traces the form factors ``--repeat`` times. Prints the medians, every run, microseconds per ray and
the median of the per-round ratios (the load of other jobs falls on both alike within a round).
"""

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
CORNELL_DATA = ROOT.parent / "shared" / "data" / "cornell_box.json"


def measure(path, repeat):
    from warprad.formfactors import compute_form_factors
    from warprad.pipeline import _make_patches, load_kernels
    from warprad.raytrace import RayScene
    from warprad.settings import BakeSettings
    from warprad.usd_in import read_scene

    scene = read_scene(path)
    patch_size = BakeSettings().patch_size_rel * scene.diagonal()  # the default bake's
    load_kernels("cpu")
    made = {m: _make_patches(scene, BakeSettings(merge_coplanar_rays=m), patch_size, None)[0] for m in (False, True)}
    rays, bvh, rays_cast = {False: [], True: []}, {False: [], True: []}, 0
    for _ in range(repeat):
        for merge in (False, True):
            start = time.perf_counter()
            ray_scene = RayScene(made[merge], "cpu", scene)
            bvh[merge].append(time.perf_counter() - start)
            start = time.perf_counter()
            ff = compute_form_factors(ray_scene, made[merge], BakeSettings(merge_coplanar_rays=merge))
            rays[merge].append(time.perf_counter() - start)
            rays_cast = ff.rays_cast
    for merge in (False, True):
        print(
            f"  {path.name:20s} {'merged' if merge else 'source triangles':16s} {made[merge].count:6d} patches "
            f"{len(made[merge].ray_triangles):8d} ray triangles  form factors {np.median(rays[merge]):6.2f} s "
            f"({', '.join(f'{t:.2f}' for t in rays[merge])}; {1e6 * np.median(rays[merge]) / rays_cast:.2f} us/ray, "
            f"{rays_cast} rays)  BVH {np.median(bvh[merge]):.3f} s"
        )
    ratio = np.median(np.array(rays[False]) / np.array(rays[True]))
    print(f"  {path.name}: source triangles / merged, median of the per-round ratios: {ratio:.2f}x")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size-mm", type=float, default=3.0)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args(argv)
    sys.path.insert(0, str(ROOT / "tools"))
    from make_cornell_dense import write

    with tempfile.TemporaryDirectory() as tmp:
        grid, dense = Path(tmp) / "cornell_8x8.usda", Path(tmp) / f"cornell_{args.size_mm:g}mm.usda"
        write(grid, data_path=CORNELL_DATA, walls_split=2)
        write(dense, data_path=CORNELL_DATA, size_mm=args.size_mm)
        for path in (grid, dense):
            measure(path, args.repeat)
    return 0


if __name__ == "__main__":
    sys.exit(main())
