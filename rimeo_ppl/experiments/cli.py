"""The subcommands of ``rimeo`` (also ``python -m rimeo_ppl``): their flags and checks,
then a call into the rooms (``docs/experiments.md``).

Every flag has help text and shows its default; values are checked by argparse (noise in
[0, 0.5], positive sizes, non-negative seeds, known methods, learner options by name and
by what the learners accept, grid keys and values) before anything runs, and the output
folder is checked for writability before the first run.  Exit codes: 0 done, 1 some runs
failed every try (the others are kept), 2 bad arguments or an unwritable / foreign output
folder, 130 interrupted (finished runs kept: the same command resumes).
"""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path

from .executors import EXECUTORS
from .schedule import run_experiment
from .spec import EXPERIMENTS, check_labelled, check_learners, experiment, learner_options
from .summary import format_summary

__all__ = ["add_demo_parser", "add_experiment_parser", "add_plot_parser",
           "add_report_parser", "add_sweep_parser", "check_out", "grid_arg", "output_error",
           "parse_option"]

#: Largest synthetic flip probability: above 0.5 a feature is more often wrong than right,
#: and "reliability" would be read as its complement.
MAX_NOISE = 0.5


def _methods(text: str) -> tuple[str, ...]:
    from ..learners import METHODS

    if text == "all":
        return tuple(METHODS)
    methods = tuple(m.strip() for m in text.split(",") if m.strip())
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        raise argparse.ArgumentTypeError(
            f"unknown method(s) {unknown or text!r}; choose from {', '.join(METHODS)} or 'all'")
    return methods


def _number(kind, ok, expected: str, must: str):
    """An argparse type: ``kind(text)`` with ``ok(value)``, else "expected ..." / "must
    be ..." naming the text."""
    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
        if not ok(v):
            raise argparse.ArgumentTypeError(f"must be {must}, got {text}")
        return v
    return parse


positive_int = _number(int, lambda v: v > 0, "a positive integer", "a positive integer")
seed_int = _number(int, lambda v: v >= 0, "a non-negative integer", "a non-negative integer")
noise_float = _number(float, lambda v: math.isfinite(v) and 0.0 <= v <= MAX_NOISE,
                      f"a number in [0, {MAX_NOISE}]", f"a flip probability in [0, {MAX_NOISE}]")
_unit_float = _number(float, lambda v: 0.0 <= v < 1.0, "a number in [0, 1)",
                      "a discount in [0, 1)")


def parse_option(text: str) -> tuple[str | None, str, object]:
    """``KEY=VALUE`` or ``METHOD:KEY=VALUE`` -> ``(method or None, key, value)``; the value
    is read as JSON (``0.1``, ``true``, ``null``, ``[1, 2]``, ``"text"``), else as a
    plain string."""
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE or METHOD:KEY=VALUE, got "
                                         f"{text!r}")
    key, raw = text.split("=", 1)
    method, _, key = key.rpartition(":")
    key = key.strip()
    if not key.isidentifier():
        raise argparse.ArgumentTypeError(f"not an option name: {key!r}")
    try:
        value = json.loads(raw)
    except ValueError:
        value = raw
    return (method.strip() or None), key, value


def _by_experiment(field: str) -> str:
    """``default: X`` (every experiment) or ``default per experiment: NAME X, ...``."""
    vals = {n: getattr(s, field) for n, s in EXPERIMENTS.items()}
    if len(set(vals.values())) == 1:
        return f"default: {next(iter(vals.values()))}, every experiment's"
    return "default per experiment: " + ", ".join(f"{n} {v}" for n, v in vals.items())


def _add_run_arguments(p, what: str) -> None:
    """The flags ``experiment`` and ``sweep`` share (sizes, methods, options, executor)."""
    p.add_argument("--methods", type=_methods, default=None, metavar="M1,M2|all",
                   help="comma-separated method keys, or 'all' (default per experiment: "
                        + "; ".join(f"{n} {','.join(s.methods)}"
                                    for n, s in EXPERIMENTS.items()) + ")")
    for flag, kind, text in (("runs", positive_int, f"independent runs{what}"),
                             ("sessions", positive_int, "sessions per run"),
                             ("trajectories", positive_int, "trajectories per session"),
                             ("length", positive_int, "steps per trajectory")):
        p.add_argument(f"--{flag}", type=kind, default=None,
                       help=f"{text} ({_by_experiment(flag)})")
    p.add_argument("--noise", type=noise_float, default=None,
                   help=f"flip probability of the noisy observation features, in [0, "
                        f"{MAX_NOISE}] ({_by_experiment('noise')})")
    p.add_argument("--seed", type=seed_int, default=None,
                   help=f"base seed >= 0; run r uses seed + r ({_by_experiment('seed')})")
    p.add_argument("--labelled", type=seed_int, default=None, metavar="K",
                   help="labelled trajectories (observed and true pairs, on a seed disjoint "
                        "from the runs' data) given to each learner's calibrate before its "
                        "first session; only learners with calibrate take them (default: 0)")
    p.add_argument("--option", type=parse_option, action="append", default=[],
                   metavar="[METHOD:]KEY=VALUE",
                   help="a learner option (repeatable), VALUE as JSON; KEY=VALUE goes to "
                        "every selected method that has the option, METHOD:KEY=VALUE to "
                        "one (default: none, the learners' defaults)")
    p.add_argument("--executor", choices=EXECUTORS, default="local",
                   help="where the runs run: 'local' (this machine's processes) or 'ray' "
                        "(Ray tasks, the 'ray' extra; see --address) (default: local)")
    p.add_argument("--address", default=None, metavar="auto|HOST:PORT",
                   help="with --executor ray: the Ray cluster to join ('auto': the one "
                        "this machine is part of, started by `ray start`) (default: a "
                        "local Ray instance started for the command)")
    p.add_argument("--jobs", type=positive_int, default=None,
                   help="local: worker processes; ray: the most runs at once (and the "
                        "CPUs of a local Ray instance) (default: local 1, in this "
                        "process; ray every CPU of the cluster)")
    p.add_argument("--retries", type=seed_int, default=1,
                   help="further tries of a failed run before it is reported; the other "
                        "runs go on (default: 1)")
    p.add_argument("--fresh", action="store_true",
                   help="discard the finished runs' shards in the output folder instead "
                        "of resuming from them (default: resume)")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar (default: shown)")


def experiment_name(text: str) -> str:
    """A named experiment or ``gym:ENV_ID``."""
    from .problems import GYM_PREFIX

    if text in EXPERIMENTS or (text.startswith(GYM_PREFIX) and len(text) > len(GYM_PREFIX)):
        return text
    raise argparse.ArgumentTypeError(f"unknown experiment {text!r}; choose from "
                                     f"{', '.join(sorted(EXPERIMENTS))}, or gym:ENV_ID "
                                     "(or --problem module:attribute)")


def _make_kwarg(text: str) -> tuple[str, object]:
    method, key, value = parse_option(text)
    if method is not None:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    return key, value


def _add_problem_arguments(p) -> None:
    """The positional NAME and the flags of a user's problem (``experiment``, ``sweep``)."""
    from .problems import PROBLEM_DEFAULTS as D

    p.add_argument("name", nargs="?", type=experiment_name, default=None,
                   metavar="NAME|gym:ENV_ID",
                   help=f"a named experiment ({', '.join(sorted(EXPERIMENTS))}) or a "
                        "discrete gymnasium environment, gym:FrozenLake-v1 (omit it with "
                        "--problem)")
    p.add_argument("--problem", default=None, metavar="MODULE:ATTRIBUTE",
                   help="your own problem instead of NAME: a TabularProblem "
                        "(rimeo_ppl.interop), or a function returning one; sizes "
                        f"default to {D['runs']} runs, {D['sessions']} sessions of "
                        f"{D['trajectories']} trajectories of {D['length']} steps, noise "
                        f"{D['noise']}, methods {','.join(D['methods'])} (default: none)")
    p.add_argument("--discount", type=_unit_float, default=None,
                   help="with gym:ENV_ID: the MDP's discount in [0, 1) (default: 0.95)")
    p.add_argument("--make", type=_make_kwarg, action="append", default=[],
                   metavar="KEY=VALUE",
                   help="with gym:ENV_ID: a gym.make keyword argument, VALUE as JSON "
                        "(repeatable; e.g. map_name=8x8, is_slippery=false) (default: none)")


def add_experiment_parser(sub) -> None:
    p = sub.add_parser(
        "experiment", help="run a named experiment (the paper's figures) or your own problem",
        description="Run a named experiment, or your own problem (gym:ENV_ID, or --problem "
                    "module:attribute; the size flags then default as --problem says): "
                    "every method on the same data streams, then "
                    "results.csv, runs.npz, results.json and the figures in --out. Each "
                    "run's shard is kept in --out/runs/ as it finishes: the same command "
                    "again resumes an interrupted experiment.")
    _add_problem_arguments(p)
    _add_run_arguments(p, "")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="output folder (default: runs/NAME)")
    p.set_defaults(func=_cmd_experiment, parser=p)


def grid_arg(text: str) -> tuple[str, tuple]:
    """``--grid KEY=V1,V2,...`` (:func:`.grid.parse_grid` with the flags' checks)."""
    from .grid import parse_grid

    validators = {"noise": noise_float, "seed": seed_int, "sessions": positive_int,
                  "trajectories": positive_int, "length": positive_int,
                  "labelled": seed_int}
    try:
        return parse_grid(text, validators)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_sweep_parser(sub) -> None:
    from .grid import GRID_FIELDS

    p = sub.add_parser(
        "sweep", help="run a named experiment over a grid of parameters and options",
        description="Run a named experiment at every point of a Cartesian grid over "
                    "experiment parameters and learner options: one folder per cell under "
                    "--out/cells/, a merged tidy table --out/results.csv (with a column per "
                    "grid key) and figures of each final metric against each parameter "
                    "(95% bands). Resumable as a whole: the same command again skips "
                    "every finished run.")
    _add_problem_arguments(p)
    p.add_argument("--grid", type=grid_arg, action="append", required=True,
                   metavar="KEY=V1,V2,...",
                   help=f"a grid axis (repeatable; cells are the Cartesian product): KEY "
                        f"one of {', '.join(GRID_FIELDS)}, or option.KEY (every selected "
                        f"method with that learner option) or option.METHOD:KEY; values "
                        f"comma-separated, as JSON (default: none, at least one needed)")
    _add_run_arguments(p, " per cell")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="output folder (default: runs/sweep-NAME)")
    p.set_defaults(func=_cmd_sweep, parser=p)


def add_plot_parser(sub) -> None:
    p = sub.add_parser(
        "plot", help="redraw an experiment's figures from its results.csv and runs.npz",
        description="Redraw every figure of a results folder (lba, kl, reliability and, "
                    "where they apply, sorting and patrol) from results.csv and runs.npz; "
                    "of a sweep folder, the metric-vs-parameter figures from its "
                    "results.csv.")
    p.add_argument("results_dir", metavar="RESULTS_DIR",
                   help="a folder written by `rimeo experiment` or `rimeo sweep`")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="where to write the figures (default: RESULTS_DIR)")
    p.set_defaults(func=_cmd_plot, parser=p)


def add_demo_parser(sub) -> None:
    p = sub.add_parser("demo", help="run the main job on built-in defaults",
                       description="onion-sim (Fig. 3 left) at a size that finishes in "
                                   "about a minute")
    p.add_argument("--out", default="runs/demo", metavar="DIR",
                   help="output folder (default: runs/demo)")
    p.add_argument("--jobs", type=positive_int, default=2,
                   help="worker processes (default: 2)")
    p.set_defaults(func=_cmd_demo, parser=p)


def add_report_parser(sub) -> None:
    p = sub.add_parser("report", help="write a results report from experiment result files",
                       description="Tables and figures of every results.json found under "
                                   "--runs-dir, beside the paper's numbers.")
    p.add_argument("--runs-dir", default="runs", metavar="DIR",
                   help="searched at any depth for results.json (default: runs)")
    p.add_argument("--out", default=None, metavar="FILE|-",
                   help="the markdown report; figures go to figures/ beside it; '-' "
                        "prints it (default: RUNS_DIR/results.md, next to the runs)")
    p.set_defaults(func=_cmd_report, parser=p)


# ---------------------------------------------------------------------- checks
def _options(args, methods) -> dict[str, dict]:
    try:
        return learner_options(methods, args.option)
    except ValueError as exc:
        args.parser.error(str(exc))


def _problem_spec(args):
    """The spec of a user's problem (``gym:ENV_ID`` or ``--problem``), or ``None`` for a
    named experiment; ``parser.error`` (exit 2) naming what is wrong."""
    from ..errors import RimeoError
    from ..extras import MissingExtraError
    from .problems import GYM_PREFIX, load_problem, problem_experiment

    name, ref = args.name, args.problem
    if name is not None and ref is not None:
        args.parser.error(f"give NAME ({name}) or --problem ({ref}), not both")
    if name is None and ref is None:
        args.parser.error("give NAME (a named experiment or gym:ENV_ID) or --problem "
                          "MODULE:ATTRIBUTE")
    if ref is None and not name.startswith(GYM_PREFIX):
        if args.discount is not None or args.make:
            args.parser.error("--discount and --make apply to gym:ENV_ID only")
        return None
    try:
        problem = load_problem(name or ref, discount=args.discount,
                               make_kwargs=dict(args.make) or None)
    except MissingExtraError as exc:
        args.parser.error(str(exc))
    except (RimeoError, TypeError, ValueError) as exc:
        args.parser.error(f"{name or '--problem ' + ref}: {exc}")
    options = _options(args, args.methods or problem_experiment(problem).methods)
    try:
        return problem_experiment(
            problem, methods=args.methods, runs=args.runs, sessions=args.sessions,
            trajectories=args.trajectories, length=args.length, noise=args.noise,
            seed=args.seed, labelled=args.labelled, method_options=options)
    except RimeoError as exc:
        args.parser.error(f"--length: {exc}")


def _base_spec(args):
    """The spec of the command's flags, checked (``parser.error`` naming the flag)."""
    spec = _problem_spec(args)
    if spec is None:
        spec = experiment(args.name, methods=args.methods, runs=args.runs,
                          sessions=args.sessions, trajectories=args.trajectories,
                          length=args.length, noise=args.noise, seed=args.seed,
                          labelled=args.labelled, method_options=_options(
                              args, args.methods or EXPERIMENTS[args.name].methods))
    if args.address is not None and args.executor != "ray":
        args.parser.error("--address applies to --executor ray only")
    return spec


def _check(args, spec, where: str = "", learners: bool = True) -> None:
    """The spec's labelled steps and learners (their options), before any run."""
    try:
        check_labelled(spec)
    except ValueError as exc:
        args.parser.error(f"{exc}{where}")
    try:
        if learners:
            check_learners(spec, where)
    except ValueError as exc:
        args.parser.error(str(exc))


def output_error(args, exc) -> None:
    """Exit 2 with one line on stderr: the output folder (``--out``) cannot be used."""
    text = " ".join(str(exc).split())
    args.parser.exit(2, f"rimeo {args.command}: error: {text}\n")


def check_out(args, path, *, file: bool = False) -> None:
    """``--out`` checked before any work: a folder that can be created and written
    (:func:`.schedule.prepare_output`), or for ``file`` a path that is not a folder, under
    no file and in a writable folder; else exit 2 with one line."""
    from .schedule import OutputFolderError, prepare_output

    path = Path(path)
    try:
        if file:  # nothing is created: the command may still find nothing to write
            if path.is_dir():
                raise OutputFolderError(f"--out {path}: a folder, expected a file path")
            for folder in (path.parent / "figures", *path.parents):
                if folder.exists():
                    if not folder.is_dir():
                        raise OutputFolderError(f"--out {path}: {folder} is a file")
                    if not os.access(folder, os.W_OK | os.X_OK):
                        raise OutputFolderError(f"--out {path}: {folder} is not writable")
                    break
        else:
            prepare_output(path, shards=False)
    except OutputFolderError as exc:
        output_error(args, exc)


def _executing(args, run):
    """Run ``run()`` with the command's exit codes (module docstring)."""
    import torch

    from ..extras import MissingExtraError
    from .executors import ExecutorError
    from .schedule import Interrupted, OutputFolderError, RunsFailedError, ShardMismatchError

    # This process is the command's own: one thread, as in the worker processes of
    # --jobs N, so that the seconds per session mean the same whatever --jobs is.
    torch.set_num_threads(1)
    try:
        return run()
    except OutputFolderError as exc:
        output_error(args, exc)
    except (ShardMismatchError, MissingExtraError, ExecutorError) as exc:
        args.parser.error(str(exc))
    except RunsFailedError as exc:
        args.parser.exit(1, f"rimeo {args.command}: error: {exc}\n")
    except Interrupted as exc:
        args.parser.exit(130, f"\nrimeo {args.command}: {exc}\n")


# ---------------------------------------------------------------------- commands
def _cmd_experiment(args) -> int:
    spec = _base_spec(args)
    _check(args, spec, learners=bool(args.option))
    out = args.out or f"runs/{spec.name}"
    check_out(args, out)  # after the arguments' checks (which create nothing), before work
    results = _executing(args, lambda: run_experiment(
        spec, out, jobs=args.jobs, progress=not args.no_progress, executor=args.executor,
        address=args.address, retries=args.retries, fresh=args.fresh))
    print(format_summary(results))
    print(f"wrote {out}/: results.csv, runs.npz, results.json and the figures "
          f"(redraw them with `rimeo plot {out}`)")
    return 0


def _cmd_sweep(args) -> int:
    from .grid import grid_cells
    from .sweep import run_sweep

    spec = _base_spec(args)
    try:
        cells = grid_cells(spec, args.grid, None, args.option)
    except ValueError as exc:
        args.parser.error(f"--grid: {exc}")
    for cell in cells:  # every cell's learners, before any run
        _check(args, cell.spec, f" ({cell.label})")
    out = args.out or f"runs/sweep-{spec.name}"
    check_out(args, out)
    res = _executing(args, lambda: run_sweep(
        spec, args.grid, out, options=args.option, executor=args.executor, jobs=args.jobs,
        address=args.address, retries=args.retries, progress=not args.no_progress,
        fresh=args.fresh))
    for cell in res["cells"]:
        label = ", ".join(f"{k}={v}" for k, v in cell["params"].items())
        lines = [f"  {m:<14} final LBA {row['lba']:.4f} ± {row.get('lba_ci', 0.0):.4f}"
                 + ("" if math.isnan(row["kl"]) else
                    f"   final KL {row['kl']:.4f} ± {row.get('kl_ci', 0.0):.4f}")
                 for m, row in cell["summary"].items()]
        print(f"{label}:\n" + "\n".join(lines))
    print(f"wrote {out}/: results.csv (tidy, a column per grid key), sweep.json, the "
          f"figures final_*_vs_*.png and one folder per cell under {out}/cells/ "
          f"(redraw with `rimeo plot {out}`)")
    return 0


def _cmd_plot(args) -> int:
    from .plots import plot_dir, plot_sweep
    from .results import ResultsFileError

    if not Path(args.results_dir).is_dir():
        args.parser.error(f"{args.results_dir}: not a folder")
    if args.out is not None:
        check_out(args, args.out)
    sweep = (Path(args.results_dir) / "sweep.json").exists()
    try:
        written = (plot_sweep if sweep else plot_dir)(args.results_dir, args.out)
    except ResultsFileError as exc:
        args.parser.exit(1, f"rimeo plot: error: {exc}\n")
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def _cmd_demo(args) -> int:
    from . import run_demo

    check_out(args, args.out)
    return _executing(args, lambda: run_demo(out=args.out, jobs=args.jobs))


def _cmd_report(args) -> int:
    from .report import ReportError, render_report, write_report

    if args.out != "-":  # the report's own path: --out, or next to the runs
        check_out(args, Path(args.runs_dir) / "results.md" if args.out is None else args.out,
                  file=True)
    try:
        if args.out == "-":
            print(render_report(args.runs_dir))
            return 0
        path = write_report(args.runs_dir, args.out)
    except ReportError as exc:
        args.parser.exit(1, f"rimeo report: error: {exc}\n")
    print(f"wrote {path}")
    return 0
