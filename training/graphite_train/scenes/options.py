"""Command-line options of the scan generator, shared by the scripts that build or read its sets."""

from __future__ import annotations

import argparse

from graphite_features.errors import InvalidArgumentError

from .dataset import ScanDataConfig
from .layout import ROOM_KINDS


def add_generator_options(parser: argparse.ArgumentParser, scenes: int = ScanDataConfig.num_scenes) -> None:
    """Add ``--scenes`` (default ``scenes``), ``--frames``, ``--drift``, ``--furniture``, ``--clutter``,
    ``--resolution``, ``--depth-bias`` and ``--room-kinds`` (defaults: ScanDataConfig's)."""
    d = ScanDataConfig
    parser.add_argument("--scenes", type=int, default=scenes, help=f"rooms of scan data (default {scenes})")
    parser.add_argument("--frames", type=int, default=d.frames_per_fragment,
                        help=f"depth frames fused into each fragment (default {d.frames_per_fragment})")
    parser.add_argument("--drift", type=float, nargs=2, default=d.drift, metavar=("M", "DEG"),
                        help="tracking drift of the fusion: random-walk step s.d. per axis, metres and degrees per frame (default 0 0)")
    parser.add_argument("--furniture", type=int, nargs=2, default=d.furniture, metavar=("MIN", "MAX"),
                        help="furniture pieces per room (default {} {})".format(*d.furniture))
    parser.add_argument("--clutter", type=int, nargs=2, default=d.clutter, metavar=("MIN", "MAX"),
                        help="clutter objects per room (default {} {})".format(*d.clutter))
    parser.add_argument("--resolution", type=int, nargs=2, default=(d.width, d.height), metavar=("W", "H"),
                        help=f"depth image size in pixels (default {d.width} {d.height})")
    parser.add_argument("--depth-bias", type=float, nargs=2, default=d.depth_bias, metavar=("MIN", "MAX"),
                        help="range of each room's smooth relative depth error s.d. (0.003: 3 mm at 1 m; default 0 0: none)")
    parser.add_argument("--room-kinds", nargs="+", default=list(d.room_kinds), choices=sorted(ROOM_KINDS), metavar="KIND",
                        help=f"kinds of room, taken in turn ({', '.join(sorted(ROOM_KINDS))}; default mixed: the shipped mix)")


def generator_config(parser: argparse.ArgumentParser, args: argparse.Namespace, **fixed) -> ScanDataConfig:
    """The ScanDataConfig the options of :func:`add_generator_options` ask for, plus ``fixed`` fields;
    a bad combination exits through ``parser.error`` with the config's message."""
    try:
        return ScanDataConfig(num_scenes=args.scenes, frames_per_fragment=args.frames, drift=tuple(args.drift),
                              furniture=tuple(args.furniture), clutter=tuple(args.clutter), width=args.resolution[0],
                              height=args.resolution[1], depth_bias=tuple(args.depth_bias), room_kinds=tuple(args.room_kinds),
                              **fixed)
    except InvalidArgumentError as e:
        parser.error(str(e))
