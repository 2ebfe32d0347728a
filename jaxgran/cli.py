"""The ``jaxgran`` command line: run, analyze and plot cyclic training of frictional disks.

    jaxgran run CONFIG.toml --out DIR     train an ensemble (progress, checkpoint per cycle)
    jaxgran analyze DIR [--json|--csv]    per-cycle table and power-law fits
    jaxgran plot DIR [--member K]         the seed's figures into DIR/figures
    jaxgran config                        print every configuration key with its default
    jaxgran sweep SWEEP.toml --out DIR    a grid of runs, a summary table, the collapse

Reduced units throughout: length = small-disk diameter, mass = disk mass; P is the 2D mean
normal stress (sigma_xx + sigma_yy) / 2, a force per length. The CLI runs in float64
unless the configuration says ``[run].precision = "float32"``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import warnings

EPILOG = """\
examples:
  jaxgran run experiments/quick.toml --out out/quick
  jaxgran analyze out/quick
  jaxgran analyze out/quick --json > fits.json
  jaxgran analyze out/quick --csv table.csv
  jaxgran plot out/quick --member 2
  jaxgran sweep experiments/sweep_mu.toml --out out/sweep_mu

An interrupted `jaxgran run` resumes from its last finished cycle when run again with the
same configuration and --out folder. Every configuration key is documented in
docs/config.md (and by `jaxgran config`).

exit status: 0 done; 2 an input that cannot be used, or a run stopped by one of its checks
(a NaN, a leg that never turns, a time step or an overlap beyond its bound): one line says
what to change, and a run's finished cycles are saved first; 130 interrupted (saved, rerun
to resume); 1 a bug (a traceback; --debug shows one for the errors above too).
"""


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxgran", description="Cyclic uniaxial training of frictional granular disks "
        "(Hertz-Mindlin with tangential history, FIRE relaxation, vmapped ensembles).",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--debug", action="store_true",
                        help="show the traceback of an input error instead of one line")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    run = sub.add_parser("run", help="train an ensemble described by a TOML file",
                         description="Train the ensemble of CONFIG; write DIR/results.npz "
                         "after every cycle (a checkpoint: rerun to resume), snapshots in "
                         "DIR/snapshots and the figures in DIR/figures.")
    run.add_argument("config", type=pathlib.Path, help="the TOML configuration")
    run.add_argument("--out", type=pathlib.Path, required=True, help="output folder")
    run.add_argument("--cycles", type=int, help="override [protocol].n_cycles")
    run.add_argument("--quiet", action="store_true", help="no progress line")
    run.add_argument("--no-resume", action="store_true",
                     help="refuse to continue an unfinished run in --out")
    analyze = sub.add_parser("analyze", help="per-cycle table and fits of a finished run",
                             description="Print the per-cycle observables (ensemble means) "
                             "and the fits A_n = A_inf + B n^-theta and X_n = a n^-b with "
                             "bootstrap errors over members, from DIR/results.npz.")
    analyze.add_argument("folder", type=pathlib.Path, help="a run's output folder")
    analyze.add_argument("--json", action="store_true", help="machine-readable output")
    analyze.add_argument("--n-min", type=int, default=1, help="first cycle used in the fits")
    analyze.add_argument("--bootstrap", type=int, default=200, help="bootstrap resamples")
    analyze.add_argument("--a-inf-from", metavar="RUN|VALUE",
                         help="a perturbed run's folder (its A_n from [perturbation]."
                         "from_cycle on) or a number: also fit A_n - A_inf = B n^-theta "
                         "with this A_inf held")
    analyze.add_argument("--a-inf-skip", type=int, default=0, metavar="K",
                         help="leave out the first K perturbed cycles of --a-inf-from's run "
                         "(a transient before A_n goes flat)")
    analyze.add_argument("--members", metavar="A:B", type=_member_range,
                         help="analyse members A..B-1 only (a subset to compare with a "
                         "run of the same packings)")
    analyze.add_argument("--csv", nargs="?", const="-", metavar="FILE",
                         help="write the per-cycle table (means and s.e.m.) as CSV to FILE, "
                         "or to stdout without FILE; no fits")
    plot = sub.add_parser("plot", help="write the seed's figures for a run",
                          description="Write Fig. 3, 4, 5, 6, 8 analogues and the network "
                          "change into DIR/figures (or --to).")
    plot.add_argument("folder", type=pathlib.Path, help="a run's output folder")
    plot.add_argument("--to", type=pathlib.Path, help="figure folder (default DIR/figures)")
    plot.add_argument("--n-min", type=int, default=1, help="first cycle used in the fits")
    plot.add_argument("--member", type=int, default=0, metavar="K",
                      help="the member whose loops Fig. 3 and Fig. 8 show (default 0)")
    plot.add_argument("--a-inf-from", type=pathlib.Path, metavar="RUN",
                      help="a perturbed run: also draw fig_memory.png, the regular A_n - "
                      "A_inf against RUN's A_inf (the seed's experimental figure)")
    plot.add_argument("--destroyed", type=pathlib.Path, metavar="RUN",
                      help="with --a-inf-from: add RUN, a run perturbed from a later cycle "
                      "on (memory destroyed mid-training), to fig_memory.png")
    plot.add_argument("--a-inf-skip", type=int, default=0, metavar="K",
                      help="leave out the first K perturbed cycles of --a-inf-from's run")
    plot.add_argument("--compare", type=pathlib.Path, nargs="+", metavar="RUN|JSON",
                      help="also draw exponents.png: theta and b against N for this run and "
                      "these (run folders, or analysis.json from `jaxgran analyze --json`)")
    compact = sub.add_parser("compact", help="write a results file small enough to commit",
                             description="Write SOURCE's results without the checkpoint and "
                             "with only the row fields the analysis and figures read "
                             "(Results.compact) to DIR/results.npz; it cannot be resumed.")
    compact.add_argument("folder", type=pathlib.Path, help="a run's output folder or file")
    compact.add_argument("--to", type=pathlib.Path, required=True, help="output folder")
    sub.add_parser("config", help="print every configuration key with its default")
    sweep = sub.add_parser("sweep", help="run a grid of configurations and compare them",
                           description="Run every point of SWEEP.toml's grid (docs/sweeps.md) "
                           "into DIR/<point> (points that differ only in contact constants "
                           "as one ensemble; rerun to resume), then write DIR/summary.txt, "
                           ".csv, .json and the collapse figure DIR/collapse.png.")
    sweep.add_argument("sweep", type=pathlib.Path, help="the sweep file")
    sweep.add_argument("--out", type=pathlib.Path, required=True, help="output folder")
    sweep.add_argument("--quiet", action="store_true", help="no progress line")
    sweep.add_argument("--summary-only", action="store_true",
                       help="run nothing: summarise the points already in DIR")
    sweep.add_argument("--n-min", type=int, default=1, help="first cycle used in the fits")
    sweep.add_argument("--bootstrap", type=int, default=200, help="bootstrap resamples")
    return parser


def main(argv=None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    args.argv = ["jaxgran", *(sys.argv[1:] if argv is None else argv)]
    if args.command is None:
        parser.print_help()
        return 2
    if args.command != "config":  # `config` only prints: no jax import (fast)
        if "jax" not in sys.modules:  # one XLA:CPU device per core ([run].devices = 0)
            from jaxgran.xla_flags import add_cpu_devices

            add_cpu_devices()
        import jax

        jax.config.update("jax_enable_x64", True)
        persistent_compilation_cache(jax)
    from jaxgran.errors import UserError

    previous = _terminate_as_interrupt() if args.command in ("run", "sweep") else None
    try:
        return {"run": _run, "analyze": _analyze, "plot": _plot, "config": _config,
                "sweep": _sweep, "compact": _compact}[args.command](args)
    except (UserError, FileNotFoundError) as err:
        if args.debug:
            raise
        message = " ".join(str(err).split())  # one line, whatever the message held
        print(f"jaxgran {args.command}: error: {message}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `jaxgran analyze DIR | head`: the reader left, no traceback
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    finally:
        if previous is not None:
            import signal

            signal.signal(signal.SIGTERM, previous)


def _terminate_as_interrupt():
    """Make SIGTERM (what a batch scheduler or ``kill`` sends) interrupt a run as Ctrl-C
    does: the members in flight are saved and a rerun resumes from them. Needed because a
    run started in the background of a script ignores SIGINT. Returns the handler it
    replaced (None off the main thread, where none can be set)."""
    import signal

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    try:
        return signal.signal(signal.SIGTERM, interrupt)
    except ValueError:
        return None


def persistent_compilation_cache(jax) -> None:
    """Keep the compiled programs of the command on disk, so that the next run of the
    same shapes (a resume, another seed, the next preset) skips their compilation: the
    main job (`experiments/quick.toml`, one cycle) took 124 s cold and 62 s warm.

    The folder is ``$JAXGRAN_CACHE`` (default ``~/.cache/jaxgran/xla``; ``0`` or ``off``
    turns it off); a ``JAX_COMPILATION_CACHE_DIR`` already set wins. Every program is
    kept, the small ones too (about 4.5 MB and 860 files for the main job's shapes): a run
    compiles hundreds of small ones, and loading one is cheaper than compiling it. A cached
    program is the same program, so results do not change bit for bit.
    """
    import os

    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return
    folder = os.environ.get("JAXGRAN_CACHE", os.path.join(
        os.path.expanduser("~"), ".cache", "jaxgran", "xla"))
    if folder.lower() in ("0", "off", "false", "no", ""):
        return
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def _run(args) -> int:
    from jaxgran.config import Config

    config = Config.from_toml(args.config)
    if args.cycles is not None:
        config = config.replace(protocol={"n_cycles": args.cycles})
    if config.readout.enabled:
        return _run_readout(args, config)
    from jaxgran.runner import check_inputs

    with warnings.catch_warnings():  # refusals before the banner; run() gives the warnings
        warnings.simplefilter("ignore")
        check_inputs(config, args.out, resume=not args.no_resume)
    from jaxgran.runlog import run_log

    with run_log(args.out, config, args.argv):  # the terminal's lines also in DIR/run.log
        return _run_logged(args, config)


def _run_logged(args, config) -> int:
    from jaxgran.runner import run

    print(f"jaxgran run {args.config} -> {args.out}: {config.members} x {config.packing.n} "
          f"disks, {config.protocol.n_cycles} cycles to P_max = {config.protocol.p_max:g} "
          f"(reduced units: length = small diameter, mass = disk mass)", file=sys.stderr)
    try:
        results = run(config, args.out, progress=not args.quiet, resume=not args.no_resume,
                      log=False)  # this command logs its own lines (_run)
    except KeyboardInterrupt:
        from jaxgran.results import Results

        done = Results.load(args.out).cycles_done if (args.out / "results.npz").exists() else 0
        print(f"\ninterrupted: {done} finished cycles are saved in {args.out / 'results.npz'}; "
              f"rerun the same command to resume", file=sys.stderr)
        return 130
    h = results.header
    print(f"done: {h['cycles_done']} cycles, {h['relaxations']} relaxations "
          f"({h['not_converged']} not converged), {h['force_evaluations']} force evaluations "
          f"per member summed, {h['wall_time_s']:.0f} s; wrote {args.out / 'results.npz'}",
          file=sys.stderr)
    from jaxgran.analysis.report import analyze, format_report

    analysis = analyze(results)
    print(format_report(analysis))
    if config.output.figures:
        from jaxgran.plots import plot

        figures = plot(results, args.out / "figures", analysis)
        for line in [f"wrote {path}" for path in figures.paths] + figures.notes():
            print(line, file=sys.stderr)
    return 0


def _run_readout(args, config) -> int:
    """``[readout]``: train each packing for every n of ``after_cycles``, then read out."""
    from jaxgran.analysis.readout import format_readout, readout_summary
    from jaxgran.protocol.readout_run import run_readout

    r = config.readout
    print(f"jaxgran run {args.config} -> {args.out}: readout of {config.members} x "
          f"{config.packing.n} disks after n = {list(r.after_cycles)} cycles at P_1 = "
          f"{config.protocol.p_max:g}, to P_2 = {r.p_ratio * config.protocol.p_max:g} "
          f"(reduced units: length = small diameter, mass = disk mass; a readout run "
          f"cannot be resumed)", file=sys.stderr)
    results = run_readout(config, args.out, progress=not args.quiet)
    h = results.header
    print(f"done: {h['relaxations']} relaxations ({h['not_converged']} not converged), "
          f"{h['wall_time_s']:.0f} s; wrote {args.out / 'results.npz'}", file=sys.stderr)
    print(format_readout(readout_summary(results)))
    if config.output.figures:
        from jaxgran.plots import plot

        figures = plot(results, args.out / "figures")
        for line in [f"wrote {path}" for path in figures.paths] + figures.notes():
            print(line, file=sys.stderr)
    return 0


def _analyze(args) -> int:
    from jaxgran.analysis.report import analyze, cycle_summary, format_report, write_csv
    from jaxgran.results import Results

    results = Results.load(args.folder)
    if args.members is not None:
        results = results.select(*args.members)
    if results.header.get("readout"):  # a readout run: its own table (no cycle fits)
        from jaxgran.analysis.readout import format_readout, readout_summary

        summary = readout_summary(results, n_boot=args.bootstrap)
        print(json.dumps(summary, indent=1) if args.json else format_readout(summary))
        return 0
    if args.csv is not None:
        if args.csv == "-":
            write_csv(cycle_summary(results), sys.stdout)
        else:
            with open(args.csv, "w", newline="", encoding="utf-8") as file:
                write_csv(cycle_summary(results), file)
            print(f"wrote {args.csv}", file=sys.stderr)
        return 0
    analysis = analyze(results, n_min=args.n_min, n_boot=args.bootstrap, a_inf=_a_inf(args))
    if args.json:
        print(json.dumps(analysis, indent=1, allow_nan=True))
    else:
        print(format_report(analysis))
    return 0


def _member_range(text: str) -> tuple[int, int]:
    try:
        a, b = (int(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give A:B, e.g. 0:10") from None
    return a, b


def _a_inf(args):
    """The measured A_inf of ``--a-inf-from`` (None without it)."""
    if args.a_inf_from is None:
        return None
    from jaxgran.analysis.asymptote import a_inf_of
    from jaxgran.errors import InputError

    try:
        return a_inf_of(args.a_inf_from, skip=args.a_inf_skip)
    except ValueError as err:
        raise InputError(f"--a-inf-from {args.a_inf_from}: {err}") from None


def _plot(args) -> int:
    from jaxgran.analysis.report import analyze
    from jaxgran.errors import InputError
    from jaxgran.plots import plot
    from jaxgran.results import Results

    results = Results.load(args.folder)
    if not 0 <= args.member < results.members:
        print(f"jaxgran plot: error: --member {args.member}: the run has {results.members} "
              f"members (0 .. {results.members - 1})", file=sys.stderr)
        return 2
    for path in args.compare or ():  # before any work
        if not path.exists():
            raise InputError(f"--compare {path}: no such file or folder; name a run folder "
                             "or an analysis.json")
    folder = args.to or args.folder / "figures"
    perturbed, a_inf = None, None
    if args.a_inf_from is not None:  # loaded once: the fit and fig_memory both use it
        from jaxgran.analysis.asymptote import measured_a_inf

        perturbed = Results.load(args.a_inf_from)
        try:
            a_inf = measured_a_inf(perturbed, skip=args.a_inf_skip)
        except ValueError as err:
            raise InputError(f"--a-inf-from {args.a_inf_from}: {err}") from None
    analysis = analyze(results, n_min=args.n_min, a_inf=a_inf)
    figures = plot(results, folder, analysis, member=args.member)
    for line in [f"wrote {path}" for path in figures.paths] + figures.notes():
        print(line)
    if args.a_inf_from is not None:
        from jaxgran.plots import NothingToPlot
        from jaxgran.plots_perturbation import plot_memory

        destroyed = None if args.destroyed is None else Results.load(args.destroyed)
        try:
            fig = plot_memory(results, perturbed, destroyed,
                              n_min=args.n_min, skip=args.a_inf_skip)
        except (ValueError, NothingToPlot) as err:
            raise InputError(f"--a-inf-from {args.a_inf_from}: {err}") from None
        fig.savefig(folder / "fig_memory.png", dpi=130)
        print(f"wrote {folder / 'fig_memory.png'}")
    if args.compare:
        from jaxgran.plots_compare import load_analysis, plot_exponents

        others = [load_analysis(path, n_min=args.n_min) for path in args.compare]
        fig = plot_exponents([analysis] + others)
        fig.savefig(folder / "exponents.png", dpi=130)
        print(f"wrote {folder / 'exponents.png'}")
    return 0


def _compact(args) -> int:
    from jaxgran.results import Results

    source = Results.load(args.folder)
    path = source.compact().save(args.to)
    print(f"{path}: {path.stat().st_size / 1e6:.1f} MB (cycles_done {source.cycles_done}, "
          f"{source.members} members; no checkpoint)")
    return 0


def _config(args) -> int:
    from jaxgran.config import Config

    for section, values in Config().to_dict().items():
        print(f"[{section}]")
        for key, value in values.items():
            print(f"{key} = {json.dumps(value)}")
        print()
    return 0


def _sweep(args) -> int:
    from jaxgran.sweep import format_summary, load_sweep, run_sweep, summarize, write_summary

    sweep = load_sweep(args.sweep)
    if not args.summary_only:
        print(f"jaxgran sweep {args.sweep} -> {args.out}: {len(sweep.points)} points in "
              f"{len(sweep.groups())} ensemble(s) (reduced units: length = small diameter, "
              f"mass = disk mass)", file=sys.stderr)
        try:
            run_sweep(sweep, args.out, progress=not args.quiet)
        except KeyboardInterrupt:
            print(f"\ninterrupted: the finished cycles are saved under {args.out}; rerun the "
                  f"same command to resume", file=sys.stderr)
            return 130
    summary = summarize(sweep, args.out, n_min=args.n_min, n_boot=args.bootstrap)
    print(format_summary(summary))
    for path in write_summary(summary, args.out):
        print(f"wrote {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
