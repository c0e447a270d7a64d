"""Bake the bundled box three ways and save what a bake computes, to check a change is bit-identical.

    python tools/snapshot_bakes.py before.npz      # on the old code
    python tools/snapshot_bakes.py after.npz       # on the new code
    python tools/snapshot_bakes.py --compare before.npz after.npz

The cases: default settings; analytic form factors (128 rays, 1/8 of the diagonal per patch); a link
threshold of 0.003 with random rays (256 a patch). Saved per case: face and point radiosity, face noise,
the form-factor values, the display scale and the energy balance.
"""

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # this checkout's warprad, not an installed one (the venv's may be another tree's)
STAGE = ROOT / "warprad" / "data" / "cornell_box.usda"
CASES = {
    "box": {},
    "box_analytic": {"form_factors": "analytic", "rays_per_patch": 128, "patch_size_rel": 1 / 8},
    "box_threshold": {"link_threshold": 0.003, "sampler": "random", "rays_per_patch": 256},
}


def snapshot(path):
    import warprad

    arrays = {}
    for name, settings in CASES.items():
        r = warprad.bake(str(STAGE), **settings)
        arrays[f"{name}_face"] = r.face_radiosity
        arrays[f"{name}_point"] = r.point_radiosity
        arrays[f"{name}_noise"] = r.face_noise
        arrays[f"{name}_links"] = r.form_factors.values
        arrays[f"{name}_scale"] = np.float64(r.display_scale)
        arrays[f"{name}_energy"] = np.array(list(r.summary["energy"].values()))
    np.savez(path, **arrays)
    print(f"saved {len(arrays)} arrays to {path}")


def compare(before, after) -> int:
    a, b = np.load(before), np.load(after)
    differ = [k for k in a.files if k not in b.files or not np.array_equal(a[k], b[k])]
    print("bit-identical" if not differ else "differ: " + ", ".join(differ))
    return 1 if differ else 0


if __name__ == "__main__":
    if sys.argv[1:2] == ["--compare"]:
        sys.exit(compare(sys.argv[2], sys.argv[3]))
    snapshot(sys.argv[1])
