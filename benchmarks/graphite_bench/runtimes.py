"""The network on one thread in three runtimes, on the same patches in one process: which describes fastest.

- ``plain``: what :class:`~graphite_features.GraphiteExtractor` runs, the network on sparse patch
  graphs (:meth:`~graphite_features.network.GraphiteNet.forward_patches`, graph building included);
- ``dense torch``: the same network on dense (P, P) patch graphs
  (:class:`~graphite_features.export.DensePatchNetwork`, what the ONNX file computes);
- ``onnxruntime``: the exported ONNX file (:func:`~graphite_features.export.export_model`) in
  onnxruntime's CPU provider, one intra-op thread.

Inputs: ``--seeds`` farthest-point patches of the 3DMatch pair's source at 2.5 cm, sensor at the
origin (:meth:`~graphite_features.GraphiteExtractor.patch_inputs`), in batches of the extractor's
size sorted by member count and cut to their widest patch, as the extractor batches them. Each
runtime runs every batch, in turn, ``--repeats`` times; the best time is kept. Descriptors only.
Also each runtime's largest difference from the plain path and the share of patches within 1e-5.

    python -m graphite_bench.runtimes [--data ../shared/data] [--seeds 1500] [--repeats 3] [--weights NAME]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"


def _batches(features: np.ndarray, mask: np.ndarray, size: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    order = np.argsort(mask.sum(axis=1), kind="stable")
    out = []
    for start in range(0, len(order), size):
        rows = order[start:start + size]
        width = int(mask[rows].sum(axis=1).max())
        out.append((rows, np.ascontiguousarray(features[rows, :width]), np.ascontiguousarray(mask[rows, :width])))
    return out


def compare(data: Path = DATA, seeds: int = 1500, repeats: int = 3, weights=None, log=print) -> dict:
    """Time the three runtimes; returns seconds, patches a second and agreement with the plain path for each."""
    import onnxruntime as ort
    import torch

    import graphite_features as gf
    from graphite_features.export import DensePatchNetwork, export_model
    from graphite_features.threads import limit_threads

    src = np.load(Path(data) / "scans" / "3dmatch_pair" / "src.npy")
    with limit_threads(1):
        ext = gf.GraphiteExtractor(weights, voxel_size=0.025, viewpoint=(0.0, 0.0, 0.0), num_seeds=seeds, num_threads=1)
        features, mask = ext.patch_inputs(src)
        batches = _batches(features, mask, ext.batch_size)
        dense = DensePatchNetwork(ext.model).eval()
        with tempfile.TemporaryDirectory() as tmp:
            path = export_model(Path(tmp) / "model.onnx", weights)
            options = ort.SessionOptions()
            options.intra_op_num_threads = options.inter_op_num_threads = 1
            session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])

        def plain(f, m):
            return ext.model.forward_patches(torch.from_numpy(f), torch.from_numpy(m), False).descriptors.numpy()

        def dense_torch(f, m):
            return dense(torch.from_numpy(f), torch.from_numpy(m)).numpy()

        def onnx(f, m):
            return session.run(["descriptors"], {"features": f, "mask": m})[0]

        runtimes = {"plain": plain, "dense torch": dense_torch, "onnxruntime": onnx}
        out = {name: {"seconds": np.inf} for name in runtimes}
        results = {}
        with torch.inference_mode():
            for _ in range(repeats):
                for name, run in runtimes.items():
                    t0 = time.perf_counter()
                    desc = np.empty((len(features), ext.model.config.descriptor_dim), dtype=np.float32)
                    for rows, f, m in batches:
                        desc[rows] = run(f, m)
                    out[name]["seconds"] = min(out[name]["seconds"], time.perf_counter() - t0)
                    results[name] = desc
    for name, row in out.items():
        diff = np.abs(results[name] - results["plain"]).max(axis=1)
        row.update(patches_per_s=len(features) / row["seconds"], ratio_to_plain=row["seconds"] / out["plain"]["seconds"],
                   max_difference=float(diff.max()), within_1e5=float((diff <= 1e-5).mean()))
        log(f"{name:12s} {row['seconds']:.3f} s  {row['patches_per_s']:.0f} patches/s  x{row['ratio_to_plain']:.2f} the plain "
            f"path's time; max |difference| {row['max_difference']:.2g}, {100 * row['within_1e5']:.1f} % within 1e-5")
    out["setting"] = {"seeds": len(features), "model": ext.model_name, "batches": len(batches), "load": os.getloadavg()}
    return out


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    ap = argparse.ArgumentParser(prog=prog or "python -m graphite_bench.runtimes", description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--seeds", type=int, default=1500)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--weights", default=None)
    args = ap.parse_args(argv)
    print(f"load {os.getloadavg()[0]:.1f}")
    compare(Path(args.data), args.seeds, args.repeats, args.weights)
    print(f"load {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
