"""Pipeline step: bake an asset stage and compose the bake into a shot layer.

    python examples/bake_shot.py ASSET.usda SHOT_DIR [--rays-per-patch N]

Writes SHOT_DIR/asset.radiosity.usda (the non-destructive bake layer over the
asset) and SHOT_DIR/shot.usda, a shot layer that sublayers the bake, so the
shot sees the asset with its baked primvars, plus the bake's summary as the
shot layer's customLayerData. The asset file is never touched.
"""

import argparse
import os
import sys
from pathlib import Path

from pxr import Sdf

import warprad


def bake_into_shot(asset: Path, shot_dir: Path, **settings) -> Path:
    shot_dir.mkdir(parents=True, exist_ok=True)
    result = warprad.bake(asset, **settings)
    bake_layer = shot_dir / f"{asset.stem}.radiosity.usda"
    result.write(bake_layer, shot_dir / f"{asset.stem}.radiosity.png")
    shot = Sdf.Layer.CreateAnonymous(".usda")
    shot.subLayerPaths.append(os.path.relpath(bake_layer, shot_dir))
    source = Sdf.Layer.FindOrOpen(str(asset))
    if source.HasDefaultPrim():
        shot.defaultPrim = source.defaultPrim
    shot.customLayerData = {
        "bake": {
            "layer": bake_layer.name,
            "patches": result.summary["patches"],
            "solver_relative_residual": result.summary["solver_relative_residual"],
        }
    }
    shot_path = shot_dir / "shot.usda"
    shot.Export(str(shot_path))
    return shot_path


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("asset", type=Path)
    parser.add_argument("shot_dir", type=Path)
    parser.add_argument("--rays-per-patch", type=int, default=512)
    args = parser.parse_args(argv)
    try:
        print(bake_into_shot(args.asset, args.shot_dir, rays_per_patch=args.rays_per_patch))
    except warprad.WarpradError as exc:
        sys.exit(f"bake_shot: error: {exc}")


if __name__ == "__main__":
    main()
