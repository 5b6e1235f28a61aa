"""The ``graphite`` command line: describe, register, reconstruct, adapt, demo, models, dump-config; train and bench when installed.

Exit status: 0 success; 1 an error (bad input, missing file, unreadable weights, ...), reported
as one line on stderr; 2 a usage error (unknown option, bad value), also one line; 3 the
registration (``register``) or a demo run did not succeed, ``reconstruct`` left the scans in more
than one component (or left some out), or ``adapt`` wrote the starting model because adaptation
did not improve its check; 130 interrupted.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from . import __version__
from .bundled import DEFAULT_MODEL, MODEL_NAMES
from .config import CPU_BATCH_SIZE, ESTIMATORS, GPU_BATCH_SIZE, ExtractorOptions, RegistrationConfig
from .errors import GraphiteError, GraphiteWarning, InvalidArgumentError, WeightsError
from .export import FORMATS as EXPORT_FORMATS
from .multiway.config import ReconstructionConfig

#: Exit status of a registration or demo run that did not succeed (fitness 0 / ground-truth check).
EXIT_NOT_SUCCESSFUL = 3

class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line on stderr (exit status 2)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def _progress(total: int, desc: str, quiet: bool, unit: str = "it"):
    """A tqdm bar on stderr: off with -q, and off by itself when stderr is not a terminal."""
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit=unit, disable=True if quiet else None, file=sys.stderr,
                dynamic_ncols=True, leave=False)


def _check_pictures(*paths) -> None:
    """Fail before any long work if a picture path has a suffix matplotlib cannot write."""
    todo = [p for p in paths if p]
    if todo:
        from .viz import check_image_path

        for p in todo:
            check_image_path(p)


def _prepare_output(path) -> Path:
    path = Path(path)
    if path.is_dir():
        raise InvalidArgumentError(f"output {str(path)!r} is a folder; give a file name")
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def describe_with_progress(extractor, cloud, seeds=None, quiet: bool = False):
    """``extractor.compute(cloud, seeds)`` with a progress bar over the patches."""
    with _progress(None, "describing", quiet, unit="patch") as bar:
        def advance(done: int, total: int) -> None:
            bar.total = total
            bar.update(done - bar.n)

        return extractor.compute(cloud, seeds, progress=advance)


def _read_seeds_file(path: str) -> np.ndarray:
    if not Path(path).is_file():
        raise InvalidArgumentError(f"seeds file {path!r} does not exist")
    try:
        seeds = np.loadtxt(path, dtype=np.int64, ndmin=1)
    except ValueError as exc:
        raise InvalidArgumentError(f"seeds file {path!r} must hold one integer index a line: {exc}") from exc
    if seeds.ndim != 1 or seeds.size == 0:
        raise InvalidArgumentError(f"seeds file {path!r} must hold one integer index a line, got shape {seeds.shape}")
    return seeds


def _npz_path(path) -> Path:
    """The file ``np.savez`` writes for ``path``: it appends ``.npz`` to any other name."""
    path = Path(path)
    return path if path.suffix == ".npz" else path.with_name(path.name + ".npz")


def _cmd_describe_many(args, ext) -> int:
    from .batch import describe_many

    if args.plot or args.plot_descriptors or args.seeds_file:
        raise InvalidArgumentError("--plot, --plot-descriptors and --seeds-file take a single input cloud")
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        # failures are reported below as errors, one line each; other warnings show as they are
        warnings.filterwarnings("ignore", message=r".*\(skipped\)$", category=GraphiteWarning)
        items = describe_many(args.clouds, args.output, workers=args.workers, client=args.scheduler, extractor=ext,
                              voxel_size=args.voxel_size, seeds=args.seeds, progress=not args.quiet)
    failed = [item for item in items if not item.ok]
    for item in failed:
        print(f"graphite describe: error: {item.input}: {item.error} (skipped)", file=sys.stderr)
    if not args.quiet:
        print(f"described {len(items) - len(failed)} of {len(items)} clouds in {time.perf_counter() - t0:.2f} s "
              f"-> {args.output}" + (f" ({len(failed)} failed)" if failed else ""))
    return 1 if failed else 0


def _cmd_describe(args) -> int:
    from .batch import describe_record, read_cloud_to_describe
    from .extractor import GraphiteExtractor

    if len(args.clouds) == 1 and (args.workers is not None or args.scheduler):
        raise InvalidArgumentError("--workers and --scheduler describe several clouds: give more than one input")
    ext = GraphiteExtractor(weights=args.weights, patch_radius=args.radius, patch_size=args.patch_size, seed=args.seed,
                            batch_size=args.batch_size, device=args.device, num_threads=args.threads, viewpoint=args.viewpoint,
                            voxel_size=args.voxel_size)
    if len(args.clouds) > 1:
        return _cmd_describe_many(args, ext)
    args.cloud = args.clouds[0]
    _check_pictures(args.plot, args.plot_descriptors)
    output = _npz_path(_prepare_output(args.output))
    seeds = _read_seeds_file(args.seeds_file) if args.seeds_file else args.seeds
    ps = read_cloud_to_describe(args.cloud, args.voxel_size)  # seeds and keypoint indices refer to its points
    t0 = time.perf_counter()
    out = describe_with_progress(ext, ps, seeds, quiet=args.quiet)
    elapsed = time.perf_counter() - t0
    np.savez(output, **describe_record(out, ps, downsampled=args.voxel_size is not None))
    if not args.quiet:
        print(f"described {len(out)} patches of {len(ps)} points in {elapsed:.2f} s -> {output}")
    if args.plot or args.plot_descriptors:
        from . import viz

        if args.plot:
            viz.plot_keypoints(ps.points, out.keypoints, out.scores, args.plot,
                               title=f"{Path(args.cloud).name}: {len(out)} keypoints coloured by score")
        if args.plot_descriptors:
            viz.plot_descriptor_colors(ps.points[out.seeds], out.descriptors, args.plot_descriptors,
                                       title=f"{Path(args.cloud).name}: descriptors as colours ({len(out)} patches)")
        if not args.quiet:
            print("wrote " + ", ".join(p for p in (args.plot, args.plot_descriptors) if p))
    return 0


def read_pairs_file(path) -> list[tuple[str, str]]:
    """(source, target) paths from a text file of "SOURCE TARGET" lines.

    Relative paths are relative to the file's folder; blank lines and ``#`` comments are skipped.
    """
    path = Path(path)
    if not path.is_file():
        raise InvalidArgumentError(f"pairs file {str(path)!r} does not exist")
    pairs = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        fields = line.split("#", 1)[0].split()
        if not fields:
            continue
        if len(fields) != 2:
            raise InvalidArgumentError(f"pairs file {str(path)!r}, line {number}: expected 'SOURCE TARGET', "
                                       f"got {len(fields)} field(s)")
        pairs.append(tuple(str(path.parent / f) for f in fields))
    if not pairs:
        raise InvalidArgumentError(f"pairs file {str(path)!r} holds no 'SOURCE TARGET' line")
    return pairs


def _register_options(args) -> dict:
    """``register``'s keywords from the register command's flags (``device`` aside: see :func:`_cmd_register`)."""
    changes = {} if args.num_seeds is None else dict(num_seeds=args.num_seeds, graphite_num_seeds=args.num_seeds)
    if args.radius_scales is not None:
        changes["graphite_radius_scales"] = tuple(args.radius_scales)
    if args.consistency_filter is not None:
        changes["consistency_filter"] = args.consistency_filter
    if args.estimator is not None:
        changes["estimator"] = args.estimator
    config = RegistrationConfig(**changes) if changes else None
    both = args.viewpoint
    viewpoint = both if args.source_viewpoint is None and args.target_viewpoint is None else (
        args.source_viewpoint if args.source_viewpoint is not None else both,
        args.target_viewpoint if args.target_viewpoint is not None else both)
    return dict(features="fpfh" if args.features == "fpfh" else args.weights or "graphite", config=config,
                icp=not args.no_icp, seed=args.seed, num_threads=args.threads, viewpoint=viewpoint,
                **({} if args.mutual_filter is None else dict(mutual_filter=args.mutual_filter)))


def _cmd_register_many(args) -> int:
    from .batch import register_many

    if args.source is not None or args.plot or args.json:
        raise InvalidArgumentError("--pairs takes no SRC/TGT, --plot or --json (every line of the output is JSON)")
    pairs = read_pairs_file(args.pairs)
    output = Path(args.output) if args.output else Path(args.pairs).with_suffix(".jsonl")
    if output.resolve() == Path(args.pairs).resolve():
        raise InvalidArgumentError(f"output {str(output)!r} would replace the pairs file; give -o OUT.jsonl")
    _prepare_output(output)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        # failures are reported below as errors, one line each
        warnings.filterwarnings("ignore", message=r".*\(skipped\)$", category=GraphiteWarning)
        items = register_many(pairs, output, workers=args.workers, client=args.scheduler, voxel_size=args.voxel_size,
                              progress=not args.quiet, device=args.device, **_register_options(args))
    failed = [item for item in items if not item.ok]
    unsuccessful = [item for item in items if item.ok and not item.summary["success"]]
    for item in failed:
        print(f"graphite register: error: {item.input}: {item.error} (skipped)", file=sys.stderr)
    if not args.quiet:
        print(f"registered {len(items) - len(failed)} of {len(items)} pairs in {time.perf_counter() - t0:.2f} s "
              f"({len(unsuccessful)} not successful, {len(failed)} failed) -> {output}")
    return 1 if failed else EXIT_NOT_SUCCESSFUL if unsuccessful else 0


def _cmd_register(args) -> int:
    from .assessment import failure_message
    from .batch import result_record
    from .io.conversion import read_point_cloud
    from .registration import estimate_voxel_size, features_on_device, register

    if args.weights is not None and args.features != "graphite":
        raise InvalidArgumentError("--weights applies to --features graphite only")
    if args.pairs:
        return _cmd_register_many(args)
    if args.source is None or args.target is None:
        raise InvalidArgumentError("give SRC and TGT, or --pairs FILE")
    if args.workers is not None or args.scheduler:
        raise InvalidArgumentError("--workers and --scheduler register many pairs: give --pairs FILE")
    _check_pictures(args.plot)
    output = _prepare_output(args.output) if args.output else None
    with _progress(1, "reading clouds", args.quiet, unit="step") as bar:
        source, target = read_point_cloud(args.source), read_point_cloud(args.target)
        voxel = args.voxel_size if args.voxel_size is not None else estimate_voxel_size(source)

        shown = ["reading clouds"]

        def advance(stage: str, done: int, total: int) -> None:
            if shown[0] != stage:  # a new stage: the bar counts its own units from 0
                shown[0] = stage
                bar.set_description_str(stage, refresh=False)
                bar.unit = "patch" if stage.startswith("describing") else "step"
                bar.reset(total=total)
            bar.n = done
            bar.refresh()

        options = _register_options(args)
        options["features"] = features_on_device(options["features"], voxel, args.device, options["config"])
        t0 = time.perf_counter()
        result = register(source, target, voxel_size=args.voxel_size, progress=advance, **options)
        elapsed = time.perf_counter() - t0
        T = np.asarray(result.transformation)
        if args.plot:
            from .viz import plot_registration

            advance("plotting", 0, 1)
            plot_registration(source, target, T, args.plot,
                              title=f"{Path(args.source).name} -> {Path(args.target).name} ({args.features}), "
                                    f"fitness {result.fitness:.3f}")
    record = result_record(result, voxel, estimated=args.voxel_size is None)
    voxel_note = "given" if args.voxel_size is not None else "estimated"
    if output:
        np.savetxt(output, T)
    if args.json:
        print(json.dumps({**record, "seconds": elapsed}))
    elif not args.quiet:
        print(np.array2string(T, precision=6, suppress_small=True))
        print(f"fitness {result.fitness:.4f}  inlier_rmse {result.inlier_rmse:.4g}  voxel_size {voxel:.4g} ({voxel_note})  "
              f"time {elapsed:.2f} s")
        if args.plot:
            print(f"wrote {args.plot}")
    elif not output:  # -q still prints the result when it goes nowhere else
        print(np.array2string(T, precision=6, suppress_small=True))
    if not record["success"]:
        print(f"graphite register: {failure_message(result.fitness, voxel, f' ({voxel_note})')}", file=sys.stderr)
        return EXIT_NOT_SUCCESSFUL
    return 0


#: The options of ``graphite reconstruct`` that ``--resume`` reads back from ``OUT_DIR/run.json``.
RECONSTRUCT_OPTIONS = ("voxel_size", "viewpoint", "features", "weights", "top_k", "neighbours", "refine", "seed")


def _resume_reconstruct(args) -> None:
    """Fill the scans and options of ``args`` from ``OUT_DIR/run.json``; refuse ones given that differ."""
    run_file = Path(args.output) / "run.json"
    if not run_file.is_file():
        raise InvalidArgumentError(f"--resume: {str(run_file)!r} does not exist; there is no run to resume in {args.output!r}")
    recorded = json.loads(run_file.read_text())
    if args.scans and [str(s) for s in args.scans] != recorded["scans"]:
        raise InvalidArgumentError(f"--resume: the scans given differ from the {len(recorded['scans'])} scans of the run in "
                                   f"{args.output!r}; give none, or the same in the same order")
    for name in RECONSTRUCT_OPTIONS:
        given, before = getattr(args, name), recorded["options"].get(name)
        if given is not None and given is not False and given != before:
            raise InvalidArgumentError(f"--resume: --{name.replace('_', '-')} {given} differs from the run's {before}; leave it out")
        setattr(args, name, before)
    args.scans = recorded["scans"]


def _cmd_reconstruct(args) -> int:
    from .multiway import reconstruct

    if args.resume:
        _resume_reconstruct(args)
    if len(args.scans) < 2:
        raise InvalidArgumentError(f"give at least two scans, got {len(args.scans)}")
    if args.weights is not None and args.features == "fpfh":
        raise InvalidArgumentError("--weights applies to --features graphite only")
    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise InvalidArgumentError(f"output {str(out)!r} is a file; give a folder")
    out.mkdir(parents=True, exist_ok=True)
    options = {name: getattr(args, name) for name in RECONSTRUCT_OPTIONS}
    (out / "run.json").write_text(json.dumps({"scans": [str(s) for s in args.scans], "options": options}, indent=1))
    changes = {k: v for k, v in (("top_k", args.top_k), ("sequence_neighbours", args.neighbours)) if v is not None}
    if args.refine:
        changes["refine"] = True
    features = "fpfh" if args.features == "fpfh" else (args.weights or "graphite")
    try:
        result = reconstruct(args.scans, args.voxel_size, viewpoint=args.viewpoint, features=features, out_dir=out,
                             config=ReconstructionConfig(**changes), workers=args.workers, client=args.scheduler,
                             seed=0 if args.seed is None else args.seed, write_map=args.map, progress=not args.quiet)
    except KeyboardInterrupt:
        print(f"graphite reconstruct: stopped; what was computed is kept in {out}: 'graphite reconstruct -o {out} --resume' "
              "continues", file=sys.stderr)
        raise
    if not args.quiet:
        print(result.summary())
        print(f"wrote {out / 'poses.json'} and report.json" + (", map.ply, map.png" if args.map else ""))
    if not result.connected:
        sizes = result.component_sizes
        left = f"; {len(result.errors)} scan(s) left out" if result.errors else ""
        print(f"graphite reconstruct: the scans form {len(sizes)} component(s) of {', '.join(map(str, sizes))} scans{left} "
              f"(see {out / 'report.json'})", file=sys.stderr)
        return EXIT_NOT_SUCCESSFUL
    return 0


def _cmd_demo(args) -> int:
    from .demo import run_demo

    status = run_demo(out_dir=args.out, quiet=args.quiet, features=args.features, weights=args.weights)
    return 0 if status == 0 else EXIT_NOT_SUCCESSFUL


def _cmd_adapt(args) -> int:
    import shlex

    from .adapt import adapt, checkpoint_path

    output = _prepare_output(args.output)
    changes = {k: v for k, v in (("minutes", args.minutes), ("steps", args.steps), ("holdout", args.holdout),
                                 ("signals", None if args.signals is None else tuple(args.signals))) if v is not None}
    command = None
    if getattr(args, "argv", None):
        # the scans' paths folded into one entry: a card names 60 files as "first ... last (60 scans)"
        scans, words = set(args.scans), []
        for word in args.argv:
            if word in scans and len(args.scans) > 3:
                if not words or not words[-1].endswith(" scans)"):
                    words.append(f"{shlex.quote(args.scans[0])} ... {shlex.quote(args.scans[-1])} ({len(args.scans)} scans)")
                continue
            words.append(shlex.quote(word))
        command = " ".join(["graphite", *words])
    try:
        result = adapt(args.scans, output, weights=args.weights, voxel_size=args.voxel_size, viewpoint=args.viewpoint,
                       seed=args.seed, keep_adapted=args.keep_adapted, resume=args.resume, progress=not args.quiet,
                       num_threads=args.threads, command=command, **changes)
    except KeyboardInterrupt:
        if checkpoint_path(output).is_file():
            print(f"graphite adapt: stopped; the checkpoint {checkpoint_path(output)} continues with --resume", file=sys.stderr)
        raise
    b, a = result.before, result.after
    line = (f"label-free check on {result.heldout} held-out scans ({a.pairs} reference pairs): inlier ratio "
            f"{100 * b.inlier_ratio:.1f} -> {100 * a.inlier_ratio:.1f} %, match recall {100 * b.match_recall:.1f} -> "
            f"{100 * a.match_recall:.1f} %, confirmed registrations {b.confirmed} -> {a.confirmed}")
    if not args.quiet:
        print(line)
        print(f"wrote {result.output} ({'the adapted model' if result.adapted else 'the starting model'}; {result.steps} steps, "
              f"{result.seconds['total'] / 60:.1f} min)")
    if not result.improved:
        what = "kept the adapted model anyway (--keep-adapted)" if result.adapted else \
            "wrote the starting model's weights instead (--keep-adapted writes the adapted ones)"
        print(f"graphite adapt: adaptation did not improve the label-free check; {what}", file=sys.stderr)
        return 0 if result.adapted else EXIT_NOT_SUCCESSFUL
    return 0


#: Commands that live in the repository's development packages, not in the installed SDK:
#: name -> (module with ``main(argv, prog)``, its folder in a checkout of the repository).
_DEV_COMMANDS = {"train": ("graphite_train.cli", "training"), "bench": ("graphite_bench.cli", "benchmarks")}


def _cmd_delegated(args) -> int:
    module_name, folder = _DEV_COMMANDS[args.command]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name and module_name.startswith(exc.name):
            raise InvalidArgumentError(
                f"'graphite {args.command}' needs the {module_name.split('.')[0]} package, which is not installed; "
                f"from a checkout of the graphite_features repository: pip install -e ./{folder}") from None
        raise
    try:
        return module.main(args.rest, prog=f"graphite {args.command}")
    except SystemExit as exc:  # the command's own --help and usage errors
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)


def model_lines(name: str) -> list[str]:
    """What ``graphite models`` prints of one model (a bundled name or a weights file), every fact read from its file."""
    from .bundled import DEFAULT_MODEL
    from .weights import load_weights, settings_from_metadata, state_dict_checksum

    model, metadata = load_weights(name)
    card, settings, g = metadata.get("model", {}), settings_from_metadata(metadata), model.graph_config
    params = sum(p.numel() for p in model.parameters())
    title = f"{card.get('name', name)} {card.get('version', '')}".strip() + (" (the default)" if name == DEFAULT_MODEL else "")
    sensor = "the sensor position expected" if settings.expects_viewpoint else "no sensor position needed"
    rows = [("for", card.get("use_for")), ("inputs", card.get("inputs")),
            ("patches", f"{settings.patch_radius_voxels:g} voxels ({settings.patch_radius_spacings:g} point spacings without "
                        f"a voxel size), {settings.patch_size} {g.sampling} members, {g.frame} frame, {sensor}"),
            ("register", "radii x " + " ".join(f"{r:g}" for r in settings.register_radius_scales)),
            ("network", f"{params:,} parameters, {model.config.descriptor_dim}-number descriptors"),
            ("trained on", card.get("trained_on")), ("recipe", card.get("recipe")), ("figures", card.get("headline")),
            ("checksum", f"{state_dict_checksum(model.state_dict())} (state dict sha256)")]
    return [title] + [f"  {label + ':':12s}{value}" for label, value in rows if value]


def _cmd_models(args) -> int:
    from .bundled import list_models
    from .weights import load_weights

    if args.card:
        if len(args.names) != 1:
            raise InvalidArgumentError("--card prints one model's card: give one NAME")
        _, metadata = load_weights(args.names[0])
        if "card" not in metadata:
            raise InvalidArgumentError(f"{args.names[0]!r} carries no model card")
        print(metadata["card"], end="" if metadata["card"].endswith("\n") else "\n")
        return 0
    blocks = ["\n".join(model_lines(name)) for name in (args.names or list_models())]
    print("\n\n".join(blocks))
    return 0


def _cmd_export(args) -> int:
    from .export import export_model

    path = export_model(args.output, args.weights, fmt=args.fmt, keypoints=args.keypoints)
    if not args.quiet:
        outputs = "descriptors, values, scores" if args.keypoints else "descriptors"
        print(f"wrote {path}: inputs features (B, P, 6) float32 and mask (B, P) bool; outputs {outputs} "
              "(see the file's metadata_props for the patch settings)")
    return 0


def _cmd_dump_config(args) -> int:
    from .config import ExtractorOptions

    print(json.dumps({"extractor": dataclasses.asdict(ExtractorOptions()),
                      "registration": dataclasses.asdict(RegistrationConfig())}, indent=2))
    return 0


def _add_threads_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--threads", type=int, default=None, metavar="N",
                   help="CPU threads (default: the cores other processes leave idle; results change with it only by float rounding (under 1e-6))")


WEIGHTS_HELP = (f"a bundled model's name ({', '.join(MODEL_NAMES)}; default {DEFAULT_MODEL}; 'graphite models' describes "
                "them) or a weights file")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``graphite`` (exposed for tests and docs)."""
    parser = _Parser(prog="graphite", description="Graphite keypoints, descriptors and registration.",
                     epilog="Exit status: 0 ok, 1 error, 2 usage error, 3 registration / reconstruction / demo / adaptation not successful.")
    parser.add_argument("--version", action="version", version=f"graphite_features {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("describe", help="keypoints, descriptors and scores of clouds, saved as .npz")
    p.add_argument("clouds", nargs="+", metavar="cloud",
                   help="point cloud or mesh file(s) (.ply, .pcd, .xyz, .xyzn, .xyzrgb, .pts, .npy, .obj, .stl, .off)")
    p.add_argument("-o", "--output", required=True,
                   help="one input: the output .npz (the suffix is added if missing): keypoints (S,3), descriptors (S,32), "
                        "scores (S,), seeds (S,), keypoint_indices (S,), and points (N,3) of the downsampled cloud with "
                        "--voxel-size; several inputs: the output folder, one NAME.npz per input")
    p.add_argument("--workers", type=int, default=None,
                   help="several inputs: worker processes, one thread each (default: one per CPU core)")
    p.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="several inputs: run on this Dask scheduler (tcp://host:8786; needs graphite-features[dask])")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--seeds", type=int, default=None,
                   help=f"number of farthest-point seeds (default {ExtractorOptions.num_seeds})")
    g.add_argument("--seeds-file", help="text file of seed indices, one per line")
    p.add_argument("--voxel-size", type=float, default=None,
                   help="voxel-downsample the cloud first (cloud units; 3DMatch: 0.025); indices then refer to it")
    p.add_argument("--radius", type=float, default=None,
                   help="patch radius in the cloud's units (default: the model's, in voxels of --voxel-size, else scaled by the point spacing)")
    p.add_argument("--patch-size", type=int, default=None, help="points per patch (default: the model's; see 'graphite models')")
    p.add_argument("--viewpoint", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="sensor position in the clouds' coordinates (0 0 0 for scans in their sensor's frame): patch frames face it")
    p.add_argument("--batch-size", type=int, default=None,
                   help=f"patches per forward pass (default: {CPU_BATCH_SIZE} on the CPU, {GPU_BATCH_SIZE} on a GPU)")
    p.add_argument("--weights", default=None, help=WEIGHTS_HELP)
    p.add_argument("--device", default="cpu", help="where the network runs: cpu (default), cuda, cuda:N or auto")
    p.add_argument("--seed", type=int, default=ExtractorOptions.seed)
    _add_threads_option(p)
    p.add_argument("--plot", metavar="PNG", help="also draw the keypoints coloured by score into this picture")
    p.add_argument("--plot-descriptors", metavar="PNG", help="also draw the descriptors as PCA colours into this picture")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar, no summary")
    p.set_defaults(func=_cmd_describe)

    p = sub.add_parser("register", help="register SRC onto TGT; prints the 4x4 transformation")
    p.add_argument("source", nargs="?", help="source cloud file (the transformation maps it into TGT)")
    p.add_argument("target", nargs="?", help="target cloud file")
    p.add_argument("--pairs", metavar="FILE", default=None,
                   help="register many pairs instead: a text file of 'SOURCE TARGET' lines (paths relative to its folder; "
                        "# comments); writes one JSON line per pair to -o (default FILE with suffix .jsonl)")
    p.add_argument("--workers", type=int, default=None,
                   help="with --pairs: worker processes, one thread each (default: one per CPU core)")
    p.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="with --pairs: run on this Dask scheduler (tcp://host:8786; needs graphite-features[dask])")
    p.add_argument("--voxel-size", type=float, default=None, help="voxel in the clouds' units (default: estimated)")
    p.add_argument("--features", choices=("graphite", "fpfh"), default="graphite")
    p.add_argument("--weights", default=None, help=WEIGHTS_HELP)
    p.add_argument("--device", default="cpu", help="where the Graphite network runs: cpu (default), cuda, cuda:N or auto")
    p.add_argument("--num-seeds", type=int, default=None,
                   help=f"patches per cloud (default: {RegistrationConfig.graphite_num_seeds} Graphite, {RegistrationConfig.num_seeds} FPFH)")
    p.add_argument("--radius-scales", type=float, nargs="+", default=None, metavar="S",
                   help="Graphite: describe at these multiples of the model's patch radius, side by side (default: "
                        "the model's own, see 'graphite models'; 1: one radius, faster)")
    p.add_argument("--consistency-filter", action=argparse.BooleanOptionalAction, default=None,
                   help="keep only the spatially consistent matches before RANSAC (default: "
                        f"{'on' if RegistrationConfig().consistency_filter else 'off'})")
    p.add_argument("--estimator", choices=ESTIMATORS, default=None,
                   help=f"how the pose comes from the matches: consensus (RANSAC, then candidate matches and consensus "
                        f"where its pose has few inliers) or ransac alone (default: {RegistrationConfig().estimator})")
    p.add_argument("--mutual-filter", action=argparse.BooleanOptionalAction, default=None,
                   help="match mutual nearest neighbours only (default), or every patch's nearest")
    p.add_argument("--no-icp", action="store_true", help="skip the ICP refinement")
    p.add_argument("--viewpoint", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="sensor position shared by both clouds' coordinates (0 0 0 for scans in their sensor's frame): patch "
                        "frames face it (default: a PCD file's VIEWPOINT when the model expects one)")
    p.add_argument("--source-viewpoint", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="the source's sensor position in its coordinates (over --viewpoint)")
    p.add_argument("--target-viewpoint", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="the target's sensor position in its coordinates (over --viewpoint)")
    p.add_argument("--seed", type=int, default=0)
    _add_threads_option(p)
    p.add_argument("-o", "--output", help="write the 4x4 transformation to this text file (--pairs: the JSON-lines file)")
    p.add_argument("--json", action="store_true",
                   help="print a JSON object instead of text: transformation, fitness, inlier_rmse, voxel_size, "
                        "voxel_size_estimated, success, seconds")
    p.add_argument("--plot", metavar="PNG", help="also draw a before/after picture of the registration")
    p.add_argument("-q", "--quiet", action="store_true",
                   help="no progress bar, no summary: only the transformation, and nothing with -o")
    p.set_defaults(func=_cmd_register)

    p = sub.add_parser("reconstruct", help="put many scans in one frame: poses.json (and a map) in OUT_DIR")
    p.add_argument("scans", nargs="*", metavar="SCAN",
                   help="two or more scans (.ply, .pcd, .npy, .las, .e57, ...), in capture order when they have one")
    p.add_argument("-o", "--output", required=True, metavar="OUT_DIR",
                   help="output folder: poses.json, report.json, run.json and the cache of descriptors and pairs (a rerun reads them)")
    p.add_argument("--voxel-size", type=float, default=None, help="voxel in the scans' units (default: estimated; 3DMatch: 0.025)")
    p.add_argument("--viewpoint", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="sensor position in every scan's coordinates (0 0 0 for scans in their sensor's frame; default: each "
                        "file's own, a PCD's VIEWPOINT)")
    p.add_argument("--features", choices=("graphite", "fpfh"), default=None, help="what describes the scans (default graphite)")
    p.add_argument("--weights", default=None, help=WEIGHTS_HELP + " (graphite-outdoor for outdoor laser scans)")
    p.add_argument("--workers", type=int, default=None, help="worker processes, one thread each (default: one per CPU core)")
    p.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="run on this Dask scheduler (tcp://host:8786; needs graphite-features[dask]; the workers must read "
                        "the scans and OUT_DIR at the same paths)")
    p.add_argument("--top-k", type=int, default=None,
                   help="pair each scan with its K most similar scans by global signature (default: "
                        f"{ReconstructionConfig.top_k})")
    p.add_argument("--neighbours", type=int, default=None, metavar="W",
                   help="also pair each scan with the next W scans in input order (default: "
                        f"{ReconstructionConfig.sequence_neighbours}; 0 for scans in no particular order)")
    p.add_argument("--refine", action="store_true", default=None,
                   help="refine the solved poses by multiway ICP (each kept pair again by ICP from them, then solved again)")
    p.add_argument("--map", action="store_true", help="also write map.ply (the largest component fused) and map.png (its top view)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run recorded in OUT_DIR (after Ctrl-C): its scans and options; SCAN may be left out")
    p.add_argument("--seed", type=int, default=None, help="seeds patches, RANSAC and the signatures' codebook (default 0)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars, no summary")
    p.set_defaults(func=_cmd_reconstruct)

    p = sub.add_parser("demo", help="register the bundled real scan pair and compare with ground truth")
    p.add_argument("--out", default="graphite_demo",
                   help="output folder for transformations and before_after.png (default graphite_demo)")
    p.add_argument("--features", choices=("graphite", "fpfh", "both"), default="both")
    p.add_argument("--weights", default=None, help=WEIGHTS_HELP)
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar, no report")
    p.set_defaults(func=_cmd_demo)

    from .adapt.run import SIGNALS, AdaptConfig

    p = sub.add_parser("adapt", help="adapt a model to your own scans without labels; writes a weights file")
    p.add_argument("scans", nargs="+", metavar="SCAN",
                   help="at least 5 scans of one kind (.ply, .pcd, .npy, .xyz, .las, .e57, ...); only they and the weights are read")
    p.add_argument("-o", "--output", required=True, help="the adapted weights file (.pt); its checkpoint goes beside it (.pt.ckpt)")
    p.add_argument("--weights", default=None, help="the starting model: " + WEIGHTS_HELP)
    p.add_argument("--voxel-size", type=float, default=None, help="voxel in the scans' units (default: estimated; 3DMatch: 0.025)")
    p.add_argument("--viewpoint", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="sensor position in every scan's coordinates (0 0 0 for scans in their sensor's frame; default: "
                        "each file's own, a PCD's VIEWPOINT)")
    p.add_argument("--steps", type=int, default=None,
                   help=f"optimiser steps (default {AdaptConfig.steps}); fewer when --minutes runs out first")
    p.add_argument("--minutes", type=float, default=None,
                   help=f"wall-clock budget of the whole run (default {AdaptConfig.minutes:g}): fewer steps when they would not fit")
    p.add_argument("--signals", nargs="+", choices=SIGNALS, default=None,
                   help=f"what to learn from (default: {' '.join(AdaptConfig.signals)})")
    p.add_argument("--holdout", type=float, default=None,
                   help=f"share of the scans held out for the label-free check (default {AdaptConfig.holdout:g})")
    p.add_argument("--keep-adapted", action="store_true",
                   help="write the adapted model even when the label-free check finds it no better")
    p.add_argument("--resume", action="store_true", help="continue from the checkpoint beside the output (after Ctrl-C)")
    p.add_argument("--seed", type=int, default=0)
    _add_threads_option(p)
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar, no summary")
    p.set_defaults(func=_cmd_adapt)

    p = sub.add_parser("models", help="describe the bundled models (or weights files): use, inputs, settings, training, figures, checksum")
    p.add_argument("names", nargs="*", metavar="NAME", help="bundled model names or weights files (default: every bundled model)")
    p.add_argument("--card", action="store_true", help="print the model card (Markdown) of one NAME instead")
    p.set_defaults(func=_cmd_models)

    p = sub.add_parser("export", help="write a model as an ONNX file that runs without this package (onnxruntime)")
    p.add_argument("-o", "--output", required=True, help="the file to write (.onnx)")
    p.add_argument("--weights", default=None, help=WEIGHTS_HELP)
    p.add_argument("--format", dest="fmt", choices=EXPORT_FORMATS, default="onnx", help="the file's format (default onnx)")
    p.add_argument("--keypoints", action="store_true", help="also output the keypoint values and scores (default: descriptors only)")
    p.add_argument("-q", "--quiet", action="store_true", help="no summary")
    p.set_defaults(func=_cmd_export)

    for name, help_text in (("train", "train GraphiteNet and write a weights file (needs ./training installed)"),
                            ("bench", "benchmark Graphite against Open3D FPFH (needs ./benchmarks installed)")):
        p = sub.add_parser(name, help=help_text, add_help=False, prefix_chars="\0")
        p.add_argument("rest", nargs=argparse.REMAINDER, help="options of the command (see its --help)")
        p.set_defaults(func=_cmd_delegated)

    p = sub.add_parser("dump-config", help="print the default configuration as JSON")
    p.set_defaults(func=_cmd_dump_config)
    parser.commands = tuple(sub.choices)
    return parser


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``graphite`` console script; returns the exit status (never raises SystemExit)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version and usage errors
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    if not getattr(args, "func", None):
        print(f"graphite: error: give a command: {', '.join(parser.commands)} (see 'graphite --help')", file=sys.stderr)
        return 2
    prog = f"graphite {args.command}"
    args.argv = list(sys.argv[1:] if argv is None else argv)

    def show_warning(message, category, filename, lineno, file=None, line=None):
        print(f"{prog}: warning: {_one_line(message)}", file=sys.stderr)

    try:
        with warnings.catch_warnings():
            warnings.showwarning = show_warning
            return int(args.func(args) or 0)
    except (GraphiteError, OSError) as exc:
        hint = ""
        if isinstance(exc, WeightsError) and getattr(args, "weights", "") is None:
            hint = "; pass --weights NAME_OR_PATH" + (" or --features fpfh" if hasattr(args, "features") else "")
        print(f"{prog}: error: {_one_line(exc)}{hint}", file=sys.stderr)
        return 1
    except ImportError as exc:  # an optional dependency (matplotlib for --plot)
        print(f"{prog}: error: {_one_line(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
