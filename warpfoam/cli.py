"""The ``warpfoam`` command: run, info, plot, export."""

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


def cmd_run(args) -> int:
    from .runner import RunError, Runner
    from .scene import SceneError, load_scene, stability_warnings

    try:
        scene = load_scene(args.scene)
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
    partial = os.path.join(os.path.dirname(os.path.abspath(out)), "." + os.path.basename(out) + ".partial.png")
    try:
        plot_file(args.file, partial)
        os.replace(partial, out)
    except (ValueError, KeyError) as err:
        return _fail(_one_line(err))
    except OSError as err:
        print(f"warpfoam: error: {out}: cannot write: {err.strerror or _one_line(err)}", file=sys.stderr)
        return 4
    finally:
        if os.path.exists(partial):
            os.remove(partial)
    print(f"wrote {out}")
    return 0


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
    run.set_defaults(func=cmd_run)
    info = sub.add_parser("info", help="what an H5MD file holds")
    info.add_argument("file")
    info.set_defaults(func=cmd_info)
    plot = sub.add_parser("plot", help="PNG of an H5MD file")
    plot.add_argument("file")
    plot.add_argument("-o", "--output", default=None)
    plot.add_argument("--overwrite", action="store_true")
    plot.set_defaults(func=cmd_plot)
    export = sub.add_parser("export", help="convert a trajectory")
    export.add_argument("file")
    export.add_argument("--gsd", action="store_true", help="GSD trajectory (OVITO, HOOMD)")
    export.add_argument("-o", "--output", default=None)
    export.add_argument("--overwrite", action="store_true")
    export.set_defaults(func=cmd_export)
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
