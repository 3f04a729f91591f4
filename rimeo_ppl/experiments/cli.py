"""``rimeo experiment NAME ...``, ``rimeo sweep NAME --grid ...`` and ``rimeo plot
RESULTS_DIR`` (also ``python -m rimeo_ppl``).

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

from . import EXPERIMENTS, experiment, format_summary, run_experiment
from .executors import EXECUTORS

__all__ = ["add_experiment_parser", "add_plot_parser", "add_sweep_parser", "check_out",
           "grid_arg", "learner_options", "output_error", "parse_option"]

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


def positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return v


def seed_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}"
                                         ) from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative integer, got {text}")
    return v


def noise_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in [0, {MAX_NOISE}], got "
                                         f"{text!r}") from None
    if not math.isfinite(v) or not 0.0 <= v <= MAX_NOISE:
        raise argparse.ArgumentTypeError(f"must be a flip probability in [0, {MAX_NOISE}], "
                                         f"got {text}")
    return v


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
    p.add_argument("--runs", type=positive_int, default=None,
                   help=f"independent runs{what} ({_by_experiment('runs')})")
    p.add_argument("--sessions", type=positive_int, default=None,
                   help=f"sessions per run ({_by_experiment('sessions')})")
    p.add_argument("--trajectories", type=positive_int, default=None,
                   help=f"trajectories per session ({_by_experiment('trajectories')})")
    p.add_argument("--length", type=positive_int, default=None,
                   help=f"steps per trajectory ({_by_experiment('length')})")
    p.add_argument("--noise", type=noise_float, default=None,
                   help=f"flip probability of the noisy observation features, in [0, "
                        f"{MAX_NOISE}] ({_by_experiment('noise')})")
    p.add_argument("--seed", type=seed_int, default=None,
                   help=f"base seed >= 0; run r uses seed + r ({_by_experiment('seed')})")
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
    from .problems import PROBLEM_DEFAULTS

    p.add_argument("name", nargs="?", type=experiment_name, default=None,
                   metavar="NAME|gym:ENV_ID",
                   help=f"a named experiment ({', '.join(sorted(EXPERIMENTS))}) or a "
                        "discrete gymnasium environment, gym:FrozenLake-v1 (omit it with "
                        "--problem)")
    p.add_argument("--problem", default=None, metavar="MODULE:ATTRIBUTE",
                   help="your own problem instead of NAME: a TabularProblem "
                        "(rimeo_ppl.interop), or a function returning one; sizes "
                        f"default to {PROBLEM_DEFAULTS['runs']} runs, "
                        f"{PROBLEM_DEFAULTS['sessions']} sessions of "
                        f"{PROBLEM_DEFAULTS['trajectories']} trajectories of "
                        f"{PROBLEM_DEFAULTS['length']} steps, noise "
                        f"{PROBLEM_DEFAULTS['noise']}, methods "
                        f"{','.join(PROBLEM_DEFAULTS['methods'])} (default: none)")
    p.add_argument("--discount", type=_unit_float, default=None,
                   help="with gym:ENV_ID: the MDP's discount in [0, 1) (default: 0.95)")
    p.add_argument("--make", type=_make_kwarg, action="append", default=[],
                   metavar="KEY=VALUE",
                   help="with gym:ENV_ID: a gym.make keyword argument, VALUE as JSON "
                        "(repeatable; e.g. map_name=8x8, is_slippery=false) (default: none)")


def _unit_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1), got {text!r}") from None
    if not 0.0 <= v < 1.0:
        raise argparse.ArgumentTypeError(f"must be a discount in [0, 1), got {text}")
    return v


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
    methods = args.methods
    try:
        return problem_experiment(
            problem, methods=methods, runs=args.runs, sessions=args.sessions,
            trajectories=args.trajectories, length=args.length, noise=args.noise,
            seed=args.seed, method_options=learner_options(
                methods or problem_experiment(problem).methods, args.option, args.parser))
    except RimeoError as exc:
        args.parser.error(f"--length: {exc}")


def grid_arg(text: str) -> tuple[str, tuple]:
    """``--grid KEY=V1,V2,...`` (:func:`.sweep.parse_grid` with the flags' checks)."""
    from .sweep import parse_grid

    validators = {"noise": noise_float, "seed": seed_int, "sessions": positive_int,
                  "trajectories": positive_int, "length": positive_int}
    try:
        return parse_grid(text, validators)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_sweep_parser(sub) -> None:
    from .sweep import GRID_FIELDS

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


def learner_options(methods, options, parser=None) -> dict[str, dict]:
    """Per-method learner options from parsed ``--option`` values, checked by name against
    each method's options (``parser.error`` or ``ValueError`` on an unknown one)."""
    from ..learners import METHODS

    def fail(msg):
        if parser is not None:
            parser.error(msg)
        raise ValueError(msg)

    per: dict[str, dict] = {m: {} for m in methods}
    for method, key, value in options:
        targets = [method] if method else list(methods)
        if method and method not in methods:
            fail(f"--option {method}:{key}: {method!r} is not among the selected methods "
                 f"({', '.join(methods)})")
        has = [m for m in targets if key in METHODS[m]._options]
        if not has:
            known = sorted({k for m in targets for k in METHODS[m]._options})
            fail(f"--option {key}: not an option of {', '.join(targets)} (known: "
                 f"{', '.join(known)})")
        for m in has:
            try:
                per[m][key] = _like(METHODS[m]._options[key], value)
            except TypeError as exc:
                fail(f"--option {key}={json.dumps(value)} for {m}: {exc}")
    return {m: o for m, o in per.items() if o}


def _like(default, value):
    """``value`` in the type of an option's ``default`` (int -> float and list -> tuple
    allowed; a ``None`` default accepts anything the learner takes)."""
    if default is None or value is None:
        return value
    kind = type(default)
    if kind is bool:
        ok = isinstance(value, bool)
    elif kind is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif kind is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif kind in (tuple, list):
        ok = isinstance(value, (list, tuple)) and len(value) == len(default)
        value = kind(value) if ok else value
    else:
        ok = isinstance(value, kind)
    if not ok:
        raise TypeError(f"expects a {kind.__name__} like {json.dumps(default)}")
    return value


def _check_learners(spec, parser, where: str = "") -> None:
    """Build each learner once with its options: the learners' own checks, before any run."""
    from ..learners import make_learner
    from . import runner
    from .runner import _load_domain

    mdp = _load_domain(spec.domain).mdp()
    for m in spec.methods:
        opts = {"horizon": spec.length, **spec.learner_options,
                **spec.method_options.get(m, {})}
        if m in runner.ORACLES:  # given the true P(psi)
            opts.setdefault("reliability", _load_domain(spec.domain).true_reliability(
                spec.noise))
        try:
            make_learner(m, mdp, seed=0, **opts)
        except (TypeError, ValueError) as exc:
            parser.error(f"--option for {m}{where}: {exc}")


def _base_spec(args):
    spec = _problem_spec(args)
    if spec is not None:
        if args.address is not None and args.executor != "ray":
            args.parser.error("--address applies to --executor ray only")
        return spec
    methods = args.methods or EXPERIMENTS[args.name].methods
    spec = experiment(args.name, methods=args.methods, runs=args.runs, sessions=args.sessions,
                      trajectories=args.trajectories, length=args.length, noise=args.noise,
                      seed=args.seed,
                      method_options=learner_options(methods, args.option, args.parser))
    if args.address is not None and args.executor != "ray":
        args.parser.error("--address applies to --executor ray only")
    return spec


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


def _cmd_experiment(args) -> int:
    spec = _base_spec(args)
    if args.option:
        _check_learners(spec, args.parser)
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
    from .sweep import grid_cells, run_sweep

    spec = _base_spec(args)
    try:
        cells = grid_cells(spec, args.grid, None, args.option)
    except ValueError as exc:
        args.parser.error(f"--grid: {exc}")
    for cell in cells:  # every cell's learners, before any run
        _check_learners(cell.spec, args.parser, f" ({cell.label})")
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


def _cmd_plot(args) -> int:
    from .plots import ResultsFileError, plot_dir

    if not Path(args.results_dir).is_dir():
        args.parser.error(f"{args.results_dir}: not a folder")
    if args.out is not None:
        check_out(args, args.out)
    try:
        if (Path(args.results_dir) / "sweep.json").exists():
            from .sweep import plot_sweep

            written = plot_sweep(args.results_dir, args.out)
        else:
            written = plot_dir(args.results_dir, args.out)
    except ResultsFileError as exc:
        args.parser.exit(1, f"rimeo plot: error: {exc}\n")
    print("wrote " + ", ".join(str(p) for p in written))
    return 0
