"""What :func:`~graphite_features.reconstruct` keeps in its output folder, so a rerun or ``--resume`` redoes nothing.

Layout of ``OUT_DIR``::

    poses.json            the result: one pose and component per scan, in input order
    report.json           scans, pairs tried and why, each pair's measures and verdict, components, timings
    run.json              the scans and options of the run (``graphite reconstruct --resume`` reads it)
    map.ply, map.png      with ``--map``: the fused cloud of the largest component and its top view
    cache/scans/KEY.npz   one described scan each (:func:`~graphite_features.multiway.tasks.describe_scan`)
    cache/inputs/         clouds given in memory, written for the workers to read
    cache/pairs.jsonl     one registered pair a line, appended as each finishes

A scan's key hashes its file (resolved path, size, modification time) and the describing settings;
a pair's key hashes its two scans' keys and the registration settings, so changed settings or a
changed file are described or registered afresh and nothing stale is reused. Every file is
written whole or not at all (a temporary name, then renamed; a torn last line of ``pairs.jsonl`` is
skipped on reading), so an interrupted run loses only the work in flight.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path

import numpy as np

from ..extractor import GraphiteExtractor
from ..weights import file_version, state_dict_checksum
from .tasks import RECORD_VERSION, DescribeSettings, PairSettings, write_npz

CACHE = "cache"


def _version() -> str:
    from .. import __version__  # read when called: the package's __init__ imports this module before defining it

    return __version__


def _digest(payload) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:24]


def describer_key(describer: GraphiteExtractor | str) -> dict:
    """What shapes a describer's output: FPFH, or the network's checksum and the extractor's options."""
    if isinstance(describer, str):
        return {"features": describer}
    options = {k: v for k, v in dataclasses.asdict(describer.options).items() if k not in ("device", "num_threads", "batch_size")}
    return {"features": "graphite", "weights_sha256": state_dict_checksum(describer.model.state_dict()), "options": options,
            "patch_radius": describer.patch_radius, "patch_size": describer.patch_size}


def describe_key(settings: DescribeSettings, viewpoint) -> dict:
    """The settings part of a scan's key (``viewpoint``: the one given for the scan, or None)."""
    return {"voxel": settings.voxel, "describer": describer_key(settings.describer), "config": dataclasses.asdict(settings.config),
            "seed": settings.seed, "viewpoint": None if viewpoint is None else [float(v) for v in viewpoint], "version": _version()}


def file_identity(path: str | os.PathLike) -> dict:
    """A file's resolved path, size and modification time (a changed file gets a new key)."""
    resolved, mtime_ns, size = file_version(path)
    return {"path": resolved, "size": size, "mtime_ns": mtime_ns}


def scan_key(identity: dict, settings_key: dict) -> str:
    return _digest({"file": identity, "settings": settings_key})


def pair_key(source_key: str, target_key: str, settings: PairSettings) -> str:
    return _digest({"source": source_key, "target": target_key, "settings": dataclasses.asdict(settings), "version": _version(),
                    "record": RECORD_VERSION})


class Store:
    """The cache under ``OUT_DIR/cache``: described scans by key and registered pairs by key."""

    def __init__(self, out_dir: str | os.PathLike) -> None:
        self.root = Path(out_dir)
        self.scans_dir = self.root / CACHE / "scans"
        self.inputs_dir = self.root / CACHE / "inputs"
        self.pairs_file = self.root / CACHE / "pairs.jsonl"
        for d in (self.scans_dir, self.inputs_dir):
            d.mkdir(parents=True, exist_ok=True)
        self.pairs: dict[str, dict] = self._read_pairs()

    def scan_file(self, key: str) -> Path:
        return self.scans_dir / f"{key}.npz"

    def has_scan(self, key: str) -> bool:
        return self.scan_file(key).is_file()

    def save_scan(self, key: str, arrays: dict[str, np.ndarray]) -> Path:
        path = self.scan_file(key)
        write_npz(path, arrays)
        return path

    def _read_pairs(self) -> dict[str, dict]:
        out: dict[str, dict] = {}
        if not self.pairs_file.is_file():
            return out
        for line in self.pairs_file.read_text().splitlines():
            try:
                entry = json.loads(line)
                out[entry["key"]] = entry["record"]
            except (json.JSONDecodeError, KeyError, TypeError):
                continue  # a line torn by an interruption
        return out

    def add_pair(self, key: str, record: dict) -> None:
        """Append one registered pair (flushed at once: Ctrl-C keeps it)."""
        self.pairs[key] = record
        with open(self.pairs_file, "a") as f:
            f.write(json.dumps({"key": key, "record": record}) + "\n")
            f.flush()

    def write_json(self, name: str, payload) -> Path:
        """``OUT_DIR/name``, written whole (a temporary name, then renamed)."""
        path = self.root / name
        tmp = path.with_name(path.name + ".part")
        tmp.write_text(json.dumps(payload, indent=1))
        tmp.replace(path)
        return path
