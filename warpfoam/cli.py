"""The ``warpfoam`` command: run, info, plot, export, study, collect, reproduce."""

from __future__ import annotations

import argparse
import os
import sys


def _fail(message: str) -> int:
    print(f"warpfoam: error: {message}", file=sys.stderr)
    return 2


def _h5_file(path):
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such file")
    import h5py

    if not h5py.is_hdf5(path):
        raise ValueError(f"{path}: not an HDF5 file")
    return path


def _one_line(text) -> str:
    lines = str(text).strip().splitlines()
    return lines[0] if lines else ""


def _write_png(out, draw, bad_input) -> int:
    """``draw(path)`` into a hidden file beside ``out``, then renamed onto it:
    an existing ``out`` is replaced only by a complete picture. Exit code 2
    for ``bad_input`` errors, 4 where it cannot be written."""
    partial = os.path.join(os.path.dirname(os.path.abspath(out)), "." + os.path.basename(out) + ".partial.png")
    try:
        draw(partial)
        os.replace(partial, out)
    except bad_input as err:
        return _fail(_one_line(err))
    except OSError as err:
        print(f"warpfoam: error: {out}: cannot write: {err.strerror or _one_line(err)}", file=sys.stderr)
        return 4
    finally:
        if os.path.exists(partial):
            os.remove(partial)
    print(f"wrote {out}")
    return 0


def _print_plan(scene, device) -> int:
    """``warpfoam run --plan``: the execution plan the scene would run with
    (plan.py), and nothing run or written."""
    from .box import check_minimum_image
    from .construction import fcc_system
    from .device import resolve_device
    from .plan import resolve_plan
    from .scene import engine_config

    try:
        config = engine_config(scene, device)
        where = resolve_device(config.device)
    except ValueError as err:
        return _fail(f"--device: {err}" if device is not None else f"{scene.source}: {_one_line(err)}")
    s = scene.system
    try:
        _, radii, box_length = fcc_system(s.n_bubbles, s.gas_fraction, s.distribution, s.seed)
    except MemoryError:
        return _fail(f"{scene.source}: system.n_bubbles = {s.n_bubbles}: out of memory")
    plan = resolve_plan(config, where, n_systems=1, n_per_system=s.n_bubbles, box_lengths=[box_length],
                        radius_max=float(radii.max()))
    try:
        check_minimum_image(box_length, radii.max(), plan.skin)  # what the engine would refuse
    except ValueError as err:
        return _fail(f"{scene.source}: {err}")
    print(plan.table())
    return 0


def cmd_run(args) -> int:
    from .runner import RunError, Runner
    from .scene import SceneError, load_scene, stability_warnings

    try:
        scene = load_scene(args.scene)
        if args.plan:
            return _print_plan(scene, args.device)
        for line in stability_warnings(scene):
            print(f"warpfoam: warning: {line}", file=sys.stderr)
        runner = Runner(scene, args.out, device=args.device, overwrite=args.overwrite, resume=args.resume,
                        quiet=args.quiet, profile=args.profile, argv=["warpfoam", *args.argv])
    except (SceneError, RunError) as err:
        return _fail(str(err))
    if args.device is not None:
        from .device import resolve_device

        try:
            resolve_device(args.device)
        except ValueError as err:
            return _fail(f"--device: {err}")
    try:
        result = runner.run()
    except RunError as err:
        print(f"warpfoam: error: {_one_line(err)}", file=sys.stderr)
        return err.exit_code
    except ValueError as err:  # physical set-up the engine refuses (e.g. a box too small)
        return _fail(f"{args.scene}: {_one_line(err)}")
    except MemoryError:
        return _fail(f"{args.scene}: system.n_bubbles = {scene.system.n_bubbles}: out of memory")
    except OSError as err:  # a write that failed outside the runner's own checks
        print(f"warpfoam: error: {getattr(err, 'filename', None) or args.out}: "
              f"{err.strerror or _one_line(err)}", file=sys.stderr)
        return 4
    except KeyboardInterrupt:
        hint = runner._resume_hint()
        print(f"warpfoam: error: interrupted again: stopped at once; the output is kept as of its last "
              f"complete write{hint}", file=sys.stderr)
        return 130
    if not args.quiet:
        print(f"wrote {result['path']}" + (f" and {result['plot']}" if "plot" in result else ""))
    if "profile" in result:
        print(result["profile"])
    return 0


def cmd_info(args) -> int:
    from .h5md import summary

    try:
        print(summary(_h5_file(args.file)))
    except (OSError, ValueError, KeyError) as err:
        journal = args.file + ".journal"
        more = (f" (an interrupted write left {journal}; `warpfoam run ... --resume` rolls it back)"
                if os.path.exists(journal) else "")
        return _fail(_one_line(err) + more)
    return 0


def cmd_plot(args) -> int:
    if os.path.isdir(args.file) or args.file.endswith(".toml"):
        return cmd_plot_study(args)
    from .plot import plot_file

    out = args.output or os.path.splitext(args.file)[0] + ".png"
    if _same_file(args.file, out):
        return _fail(f"{out}: is the input file; choose another output (-o)")
    if os.path.exists(out) and not args.overwrite:
        return _fail(f"{out}: exists; pass --overwrite to replace it")
    try:
        import h5py

        with h5py.File(_h5_file(args.file), "r") as f:
            f["observables"], f["parameters/protocol"], f["particles/bubbles/position"]
    except (OSError, ValueError, KeyError) as err:
        return _fail(_one_line(err))
    # drawn into a temporary file next to the output, renamed over it when complete
    return _write_png(out, lambda path: plot_file(args.file, path), (ValueError, KeyError))


def _same_file(a, b) -> bool:
    if os.path.exists(a) and os.path.exists(b):
        return os.path.samefile(a, b)
    return os.path.realpath(a) == os.path.realpath(b)


def cmd_export(args) -> int:
    from .export import ExportError, export_gsd

    if not args.gsd:
        return _fail("export: choose a format (--gsd)")
    out = args.output or os.path.splitext(args.file)[0] + ".gsd"
    if _same_file(args.file, out):
        return _fail(f"{out}: is the input file; choose another output (-o)")
    if os.path.exists(out) and not args.overwrite:
        return _fail(f"{out}: exists; pass --overwrite to replace it")
    try:
        n = export_gsd(_h5_file(args.file), out)
    except ExportError as err:  # the output could not be written
        print(f"warpfoam: error: {_one_line(err)}", file=sys.stderr)
        return 4
    except (OSError, ValueError, KeyError) as err:
        return _fail(_one_line(err))
    print(f"wrote {out} ({n} frames)")
    return 0


# --- studies ------------------------------------------------------------------------

STUDY_EXIT_CODES = {
    0: "every run of the study is done",
    1: "some runs failed (the index and the summary say why) or are left pending",
    2: "bad input: the study file, a scene it expands to, an argument",
    4: "the study folder cannot be written",
    5: "the study is in use by another driver",
    130: "interrupted (Ctrl-C); the runs under way are checkpointed, run the same command again to go on",
    143: "terminated (SIGTERM); likewise",
}


def _executor_factory(args, runs):
    """The executor that --workers, --scheduler, --local-cluster, --batch and
    --batch-by ask for (raises StudyError for a bad --batch)."""
    from .study import DaskExecutor, ProcessExecutor, resolve_batch

    batch = resolve_batch(args.batch, runs, args.device)
    if args.scheduler is not None:
        return lambda: DaskExecutor(scheduler=args.scheduler, batch=batch, batch_by=args.batch_by)
    if args.local_cluster is not None:
        return lambda: DaskExecutor(local_workers=args.local_cluster, batch=batch, batch_by=args.batch_by)
    if getattr(args, "gpus", None) is not None:
        cards = _gpu_cards(args.gpus)
        return lambda: DaskExecutor(gpu_cards=cards, batch=batch, batch_by=args.batch_by)
    # batches share one GPU: one worker unless told otherwise
    workers = args.workers if args.workers is not None else (1 if batch > 1 else None)
    return lambda: ProcessExecutor(workers, batch=batch, batch_by=args.batch_by)


def _gpu_cards(spec: str) -> list[str]:
    """--gpus: "all" (every card this process sees: those CUDA_VISIBLE_DEVICES
    names where it is set, else each CUDA device) or a comma-separated list."""
    from .study import StudyError, check_cards

    if spec.strip() == "all":
        visible = os.environ.get("CUDA_VISIBLE_DEVICES")
        if visible is not None:
            cards = [c.strip() for c in visible.split(",") if c.strip()]
        else:
            import warp as wp

            cards = [str(i) for i in range(wp.get_cuda_device_count())]
        if not cards:
            raise StudyError("--gpus", "all", "this machine shows no CUDA device")
        return cards
    return check_cards(spec.split(","))


def _exclusive_executors(args):
    chosen = [name for name, value in (("--workers", args.workers), ("--scheduler", args.scheduler),
                                       ("--local-cluster", args.local_cluster),
                                       ("--gpus", getattr(args, "gpus", None))) if value is not None]
    if len(chosen) > 1:
        return f"{' and '.join(chosen)} exclude each other"
    for name, value in (("--workers", args.workers), ("--local-cluster", args.local_cluster)):
        if value is not None and value < 1:
            return f"{name}: must be at least 1, got {value}"
    return None


def cmd_reproduce(args) -> int:
    from .reproduce import PRESETS, figure_names, load_studies, reproduce
    from .runner import RunError
    from .study import StudyError, expand

    problem = _exclusive_executors(args)
    if problem:
        return _fail(problem)
    preset = PRESETS["quick" if args.quick else "full" if args.full else "default"]
    out = args.out or os.path.join("reproduction", preset.name)
    figures = args.figures or os.path.join(out, "figures")
    existing = [os.path.join(figures, name) for name in figure_names() if os.path.exists(os.path.join(figures, name))]
    if existing and not args.overwrite:
        return _fail(f"{existing[0]}: exists; pass --overwrite to redraw the figures (the runs already done "
                     f"are kept either way)")
    try:
        studies = load_studies(preset)
        factory = _executor_factory(args, expand(next(iter(studies.values()))))
        done = reproduce(preset, out, factory, figures_dir=figures, device=args.device, quiet=args.quiet)
    except StudyError as err:
        return _fail(str(err))
    except RunError as err:
        print(f"warpfoam: error: {_one_line(err)}", file=sys.stderr)
        return err.exit_code
    if done.get("interrupted"):
        print(f"warpfoam: reproduction ({preset.name}) interrupted; run the same command again to go on "
              f"(the finished runs are kept, the interrupted ones resume from their checkpoints)", file=sys.stderr)
        return done["interrupted"]
    for name, summary in done["failed"].items():
        print(f"warpfoam: warning: study {name}: {summary['counts']['failed']} failed, "
              f"{summary['counts']['pending']} pending ({summary['folder']})", file=sys.stderr)
    print(f"reproduction ({preset.name}): {len(done['figures'])} figures in {figures}; report {done['report']}")
    return 1 if done["failed"] else 0


def cmd_study(args) -> int:
    from .runner import RunError
    from .study import StudyError, expand, load_study, run_study, study_warnings

    problem = _exclusive_executors(args)
    if problem:
        return _fail(problem)
    try:
        study = load_study(args.study)
        runs = expand(study)
    except StudyError as err:
        return _fail(str(err))
    if not args.quiet or args.dry_run:
        for line in study_warnings(study, runs):
            print(f"warpfoam: warning: {line}", file=sys.stderr)
    try:
        factory = _executor_factory(args, runs)
    except StudyError as err:
        return _fail(str(err))
    try:
        summary = run_study(study, args.out, factory, device=args.device, retry_failed=args.retry_failed,
                            dry_run=args.dry_run, quiet=args.quiet)
    except StudyError as err:
        return _fail(str(err))
    except RunError as err:
        print(f"warpfoam: error: {_one_line(err)}", file=sys.stderr)
        return err.exit_code
    except OSError as err:
        print(f"warpfoam: error: {getattr(err, 'filename', None) or args.out}: {err.strerror or _one_line(err)}",
              file=sys.stderr)
        return 4
    counts = summary["counts"]
    if args.dry_run:
        print(f"study {study.name}: {summary['runs']} runs ({counts['done']} done, {counts['failed']} failed, "
              f"{counts['pending']} to run), {summary['planned_bubble_steps']:.3g} planned bubble-steps; "
              f"scenes and index in {summary['folder']}")
        return 0
    if not args.quiet or summary["exit_code"]:
        print(f"study {study.name}: {summary['runs']} runs: {counts['done']} done, {counts['failed']} failed, "
              f"{counts['pending'] + counts['running']} pending ({summary['folder']})",
              file=sys.stdout if summary["exit_code"] == 0 else sys.stderr)
        for run_id, label, code, reason in summary["failed"]:
            print(f"  failed {run_id} ({label}): exit {code}: {reason}", file=sys.stderr)
    return summary["exit_code"]


def cmd_collect(args) -> int:
    from .study import StudyError, collect_study, resolve_study, write_tables

    try:
        folder, study = resolve_study(args.study, args.out)
        tables = collect_study(folder, study)
        paths = write_tables(folder, tables)
    except StudyError as err:
        return _fail(str(err))
    except OSError as err:
        print(f"warpfoam: error: {getattr(err, 'filename', None) or args.study}: {err.strerror or _one_line(err)}",
              file=sys.stderr)
        return 4
    runs = sum(1 for r in tables["rows"] if r["level"] == "run")
    groups = sum(1 for r in tables["rows"] if r["level"] == "group")
    print(f"collected {runs} run rows and {groups} seed groups from {tables['runs'] - len(tables['missing'])} of "
          f"{tables['runs']} runs into {', '.join(paths)}")
    for m in tables["missing"]:
        print(f"  left out {m['id']} ({', '.join(f'{k}={v}' for k, v in m['axes'].items())}): {m['state']}"
              + (f": {m['reason']}" if m["reason"] else ""), file=sys.stderr)
    for b in tables["bingham"]:
        print(f"  Bingham phi = {b['gas_fraction']:g} (N = {b['n_bubbles']}, {b['distribution']}): "
              f"tau0 = {b['tau0']:.4g} +- {b['tau0_err']:.2g}, k = {b['k']:.4g} +- {b['k_err']:.2g}, "
              f"{b['n_points']} rates, chi2_red = {b['chi2_red']:.3g}, p = {b['p_value']:.3g}: {b['quality']}")
    return 0


def cmd_plot_study(args) -> int:
    from .study import StudyError, plot_study, resolve_study

    try:
        folder, study = resolve_study(args.file, getattr(args, "out", None))
    except StudyError as err:
        return _fail(str(err))
    out = args.output or os.path.join(folder, "study.png")
    if os.path.exists(out) and not args.overwrite:
        return _fail(f"{out}: exists; pass --overwrite to replace it")
    return _write_png(out, lambda path: plot_study(folder, path, study), (StudyError, ValueError, KeyError))


def build_parser():
    parser = argparse.ArgumentParser(prog="warpfoam", description="3D bubble dynamics of sheared wet foams.")
    sub = parser.add_subparsers(dest="command", required=True)
    from .runner import EXIT_CODES

    epilog = "exit codes:\n" + "\n".join(f"  {code:>3}  {text}" for code, text in EXIT_CODES.items())
    epilog += ("\n\nEvery error is one line on stderr, 'warpfoam: error: ...'. While it runs, the run holds "
               "DIR/<name>.lock; Ctrl-C stops it at the next chunk with a checkpoint (a second Ctrl-C stops at once).")
    run = sub.add_parser("run", help="run a scene file", epilog=epilog,
                         formatter_class=argparse.RawDescriptionHelpFormatter)
    run.add_argument("scene", help="scene file (TOML)")
    run.add_argument("--device", default=None, help="cpu, cuda, cuda:N or auto (overrides the scene)")
    run.add_argument("--out", default=".", help="output folder (default: the current one)")
    run.add_argument("--overwrite", action="store_true", help="replace existing output files")
    run.add_argument("--resume", action="store_true", help="continue from the checkpoint in --out")
    run.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    run.add_argument("--profile", action="store_true", help="print where the time went")
    run.add_argument("--plan", action="store_true",
                     help="print the execution plan (how the engine would run the scene) and exit")
    run.set_defaults(func=cmd_run)
    info = sub.add_parser("info", help="what an H5MD file holds")
    info.add_argument("file")
    info.set_defaults(func=cmd_info)
    plot = sub.add_parser("plot", help="PNG of an H5MD file, or of a study (its folder or its file)")
    plot.add_argument("file", help="an .h5md file, a study folder or a study file (.toml)")
    plot.add_argument("-o", "--output", default=None)
    plot.add_argument("--overwrite", action="store_true")
    plot.add_argument("--out", default=None, help="for a study file: the folder holding its study folder")
    plot.set_defaults(func=cmd_plot)
    export = sub.add_parser("export", help="convert a trajectory")
    export.add_argument("file")
    export.add_argument("--gsd", action="store_true", help="GSD trajectory (OVITO, HOOMD)")
    export.add_argument("-o", "--output", default=None)
    export.add_argument("--overwrite", action="store_true")
    export.set_defaults(func=cmd_export)
    study_epilog = "exit codes:\n" + "\n".join(f"  {code:>3}  {text}" for code, text in STUDY_EXIT_CODES.items())
    study = sub.add_parser("study", help="run a study file: a grid of runs (docs/studies.md)", epilog=study_epilog,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
    study.add_argument("study", help="study file (TOML)")
    study.add_argument("--out", default=".", help="folder for the study folder <out>/<name> (default: the current one)")
    study.add_argument("--workers", type=int, default=None, help="worker processes here (default: one per core)")
    study.add_argument("--scheduler", default=None, help="address of a dask.distributed scheduler")
    study.add_argument("--local-cluster", type=int, default=None, metavar="N",
                       help="start a Dask LocalCluster of N single-threaded worker processes")
    study.add_argument("--gpus", default=None, metavar="CARDS",
                       help="start a Dask cluster of one worker a GPU, each pinned to its card: all, or a list "
                            "such as 0,1 (with --device cuda: each worker's card is its cuda:0)")
    study.add_argument("--device", default=None, help="cpu, cuda, cuda:N or auto for every run (overrides the scenes)")
    study.add_argument("--batch", default="auto", metavar="N",
                       help="most runs in one engine (batch.py): auto (the default: batches on a GPU, "
                            "single runs on the CPU), off, or a number")
    study.add_argument("--batch-by", default="mixed", choices=("mixed", "rate"),
                       help="which runs share a batch: any of the same engine set-up, each system at its own "
                            "rate (mixed, the default), or only runs at the same rates (rate)")
    study.add_argument("--retry-failed", action="store_true", help="run failed runs again (a blow-up from the start)")
    study.add_argument("--dry-run", action="store_true", help="write the scenes and the index, run nothing")
    study.add_argument("--quiet", action="store_true", help="no progress line or summary")
    study.set_defaults(func=cmd_study)
    reproduce = sub.add_parser("reproduce", help="reproduce the paper's figures and claims (docs/REPRODUCTION.md)")
    size = reproduce.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="small systems and strains: minutes on a CPU")
    size.add_argument("--full", action="store_true", help="the paper's long strains at the lowest rates")
    reproduce.add_argument("--out", default=None, help="folder of the studies and the report "
                                                       "(default: reproduction/<preset>)")
    reproduce.add_argument("--figures", default=None, help="folder of the figures (default: <out>/figures)")
    reproduce.add_argument("--overwrite", action="store_true", help="redraw figures that exist")
    reproduce.add_argument("--quiet", action="store_true", help="no progress lines")
    reproduce.add_argument("--workers", type=int, default=None, help="worker processes here (default: one per core)")
    reproduce.add_argument("--scheduler", default=None, help="address of a dask.distributed scheduler")
    reproduce.add_argument("--local-cluster", type=int, default=None, metavar="N",
                       help="start a Dask LocalCluster of N single-threaded worker processes")
    reproduce.add_argument("--device", default=None, help="cpu, cuda, cuda:N or auto for every run (overrides the scenes)")
    reproduce.add_argument("--batch", default="auto", metavar="N",
                       help="most runs in one engine (batch.py): auto (the default: batches on a GPU, "
                            "single runs on the CPU), off, or a number")
    reproduce.add_argument("--batch-by", default="mixed", choices=("mixed", "rate"),
                       help="which runs share a batch: any of the same engine set-up, each system at its own "
                            "rate (mixed, the default), or only runs at the same rates (rate)")
    reproduce.set_defaults(func=cmd_reproduce)
    collect = sub.add_parser("collect", help="steady-state averages and Bingham fits of a study")
    collect.add_argument("study", help="a study folder or a study file")
    collect.add_argument("--out", default=None, help="for a study file: the folder holding its study folder")
    collect.set_defaults(func=cmd_collect)
    sub.add_parser("bench", help="time the step (warpfoam bench --help)")
    return parser


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["bench"]:  # the benchmark parses its own options
        from .benchmark import main as bench_main

        return bench_main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = argv
    try:
        return args.func(args)
    except KeyboardInterrupt:  # before or after a run's own handling
        print("warpfoam: error: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
