"""Bake a stage with the warprad of a given checkout and time its clustering calls, for side-by-side runs.

    python tools/time_clustering.py CHECKOUT STAGE OUT.json

Prints and writes (OUT.json) the bake's total wall time, its stage timings and the time and call count of
``clusters.cluster_faces``, ``build_patches``, ``scene_ray_regions``, ``faces_to_refine`` and
``source_values``; OUT.json.npz holds the face and point radiosity and the ray triangles, to check two
checkouts' bakes are bit-identical. Run each checkout in a process of its own, alternating, on one machine.
"""

import json
import sys
import time

import numpy as np

TIMED = ("cluster_faces", "build_patches", "scene_ray_regions", "faces_to_refine", "source_values")


def main(checkout, stage, out):
    sys.path.insert(0, checkout)
    import warprad
    import warprad.clusters as clusters

    spent = {}

    def timed(name):
        function = getattr(clusters, name)

        def call(*args, **kwargs):
            start = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                seconds_calls = spent.setdefault(name, [0.0, 0])
                seconds_calls[0] += time.perf_counter() - start
                seconds_calls[1] += 1

        setattr(clusters, name, call)

    for name in TIMED:
        timed(name)
    start = time.perf_counter()
    result = warprad.bake(stage)
    report = {
        "checkout": warprad.__file__,
        "stage": stage,
        "total_s": time.perf_counter() - start,
        "patches": int(result.patches.count),
        "timings_s": {k: float(v) for k, v in result.timings_s.items()},
        "calls_s_count": spent,
    }
    print(json.dumps(report, indent=1))
    with open(out, "w") as file:
        json.dump(report, file)
    np.savez(out + ".npz", face=result.face_radiosity, point=result.point_radiosity, rays=result.patches.ray_triangles)


if __name__ == "__main__":
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    main(*sys.argv[1:])
