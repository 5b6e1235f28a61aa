"""Turn a trained weights file into a bundled model: its card and inference settings written into its metadata.

The state dict (and so its checksum) is left as trained; only ``metadata["model"]`` (the card that
``graphite models`` prints) and ``metadata["inference"]`` (``graphite_features.models.ModelSettings``)
are added. The radius in point spacings is calibrated on the kind of cloud the model was trained
on, so that describing without a voxel size gives the radius the model was evaluated with:

- ``--calibrate scans``: synthetic scan fragments of the trainer's generator, voxelised at 2.5 cm
  (voxel / point spacing of a voxel grid on room surfaces);
- ``--calibrate objects``: the shared meshes sampled with 1024 points, the voxel estimated as
  ``register`` estimates it (``graphite_features.estimate_voxel_size``).

Example (from the repository root)::

    python training/scripts/package_model.py runs/graphite-scans.pt --name graphite-scans --version 1.0 \\
        --radius-voxels 16 --voxel 0.025 --expects-viewpoint --calibrate scans --register-radius-scales 1 0.75 \\
        --trained-on "..." --inputs "..." --headline "..." -o src/graphite_features/data/graphite-scans.pt
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import trimesh

from graphite_features.models import ModelSettings
from graphite_features.patches import point_spacing
from graphite_features.registration import estimate_voxel_size
from graphite_features.weights import load_weights, save_weights


def scan_voxel_per_spacing(rooms: int = 2, seed: int = 0) -> float:
    """Median voxel / point spacing of synthetic scan fragments (the trainer's generator, 2.5 cm)."""
    from graphite_train.scenes.fragments import room_fragments
    from graphite_train.scenes.fusion import FRAGMENT_VOXEL
    from graphite_train.scenes.layout import make_room

    rng = np.random.default_rng(seed)
    ratios = [FRAGMENT_VOXEL / point_spacing(f.points) for _ in range(rooms) for f in room_fragments(make_room(rng), rng)]
    return float(np.median(ratios))


def object_voxel_per_spacing(mesh_dir: Path, points: int = 1024, seed: int = 0) -> float:
    """Median of ``estimate_voxel_size`` / point spacing over the meshes sampled with ``points`` points."""
    ratios = []
    for path in sorted(mesh_dir.glob("*.ply")):
        mesh = trimesh.load(path, force="mesh")
        pts, _ = trimesh.sample.sample_surface(mesh, points, seed=seed)
        pts = np.asarray(pts, dtype=np.float64)
        ratios.append(estimate_voxel_size(pts) / point_spacing(pts))
    return float(np.median(ratios))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("weights", help="the trained weights file")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--name", required=True)
    p.add_argument("--version", required=True)
    p.add_argument("--radius-voxels", type=float, required=True, help="patch radius in voxels it was evaluated at")
    p.add_argument("--patch-size", type=int, default=225)
    p.add_argument("--voxel", type=float, default=None, help="the voxel it was evaluated at, metres (scans)")
    p.add_argument("--expects-viewpoint", action="store_true", help="frames trained facing the sensor")
    p.add_argument("--register-radius-scales", type=float, nargs="+", default=[1.0], metavar="SCALE",
                   help="patch radii register describes side by side, as multiples of the patch radius (default 1: one)")
    p.add_argument("--calibrate", choices=("scans", "objects"), required=True)
    p.add_argument("--mesh-dir", default="../shared/data/meshes")
    p.add_argument("--trained-on", required=True)
    p.add_argument("--inputs", required=True, help="what the model expects as input, one line")
    p.add_argument("--headline", required=True, help="its headline figures, one line")
    args = p.parse_args()
    ratio = scan_voxel_per_spacing() if args.calibrate == "scans" else object_voxel_per_spacing(Path(args.mesh_dir))
    settings = ModelSettings(patch_radius_voxels=args.radius_voxels, patch_radius_spacings=round(args.radius_voxels * ratio, 2),
                             patch_size=args.patch_size, expects_viewpoint=args.expects_viewpoint, voxel_size=args.voxel,
                             register_radius_scales=tuple(args.register_radius_scales))
    model, metadata = load_weights(args.weights)
    card = {"name": args.name, "version": args.version, "trained_on": args.trained_on, "inputs": args.inputs,
            "headline": args.headline, "voxel_per_spacing": round(ratio, 4), "calibrated_on": args.calibrate}
    save_weights(model, args.output, metadata={**metadata, "model": card, "inference": settings.to_dict()})
    print(json.dumps({"output": args.output, "model": card, "inference": settings.to_dict()}, indent=2))


if __name__ == "__main__":
    main()
