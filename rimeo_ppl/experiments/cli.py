"""``rimeo experiment NAME ...`` and ``rimeo plot RESULTS_DIR`` (also ``python -m rimeo_ppl``).

Every flag has help text and shows its default; values are checked by argparse (noise in
[0, 0.5], positive sizes, non-negative seeds, known methods, learner options by name and
by what the learners accept) before anything runs.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from . import EXPERIMENTS, experiment, format_summary, run_experiment

__all__ = ["add_experiment_parser", "add_plot_parser", "parse_option"]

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


def add_experiment_parser(sub) -> None:
    p = sub.add_parser(
        "experiment", help="run a named experiment (the paper's figures)",
        description="Run a named experiment: every method on the same data streams, then "
                    "results.csv, runs.npz, results.json and the figures in --out.")
    p.add_argument("name", choices=sorted(EXPERIMENTS), help="the experiment")
    p.add_argument("--methods", type=_methods, default=None, metavar="M1,M2|all",
                   help="comma-separated method keys, or 'all' (default per experiment: "
                        + "; ".join(f"{n} {','.join(s.methods)}"
                                    for n, s in EXPERIMENTS.items()) + ")")
    p.add_argument("--runs", type=positive_int, default=None,
                   help=f"independent runs ({_by_experiment('runs')})")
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
    p.add_argument("--jobs", type=positive_int, default=1,
                   help="worker processes (default: 1, in this process)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="output folder (default: runs/NAME)")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar (default: shown)")
    p.set_defaults(func=_cmd_experiment, parser=p)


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


def _check_learners(spec, parser) -> None:
    """Build each learner once with its options: the learners' own checks, before any run."""
    from ..learners import make_learner
    from .runner import _load_domain

    mdp = _load_domain(spec.domain).mdp()
    for m in spec.methods:
        opts = {"horizon": spec.length, **spec.learner_options,
                **spec.method_options.get(m, {})}
        if m == "robust-oracle":
            opts.setdefault("reliability", _load_domain(spec.domain).true_reliability(
                spec.noise))
        try:
            make_learner(m, mdp, seed=0, **opts)
        except (TypeError, ValueError) as exc:
            parser.error(f"--option for {m}: {exc}")


def _cmd_experiment(args) -> int:
    methods = args.methods or EXPERIMENTS[args.name].methods
    spec = experiment(args.name, methods=args.methods, runs=args.runs, sessions=args.sessions,
                      trajectories=args.trajectories, length=args.length, noise=args.noise,
                      seed=args.seed,
                      method_options=learner_options(methods, args.option, args.parser))
    if args.option:
        _check_learners(spec, args.parser)
    out = args.out or f"runs/{spec.name}"
    # This process is the command's own: one thread, as in the worker processes of
    # --jobs N, so that the seconds per session mean the same whatever --jobs is.
    import torch

    torch.set_num_threads(1)
    results = run_experiment(spec, out, jobs=args.jobs, progress=not args.no_progress)
    print(format_summary(results))
    print(f"wrote {out}/: results.csv, runs.npz, results.json and the figures "
          f"(redraw them with `rimeo plot {out}`)")
    return 0


def add_plot_parser(sub) -> None:
    p = sub.add_parser(
        "plot", help="redraw an experiment's figures from its results.csv and runs.npz",
        description="Redraw every figure of a results folder (lba, kl, reliability and, "
                    "where they apply, sorting and patrol) from results.csv and runs.npz.")
    p.add_argument("results_dir", metavar="RESULTS_DIR",
                   help="a folder written by `rimeo experiment`")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="where to write the figures (default: RESULTS_DIR)")
    p.set_defaults(func=_cmd_plot, parser=p)


def _cmd_plot(args) -> int:
    from .plots import ResultsFileError, plot_dir

    if not Path(args.results_dir).is_dir():
        args.parser.error(f"{args.results_dir}: not a folder")
    try:
        written = plot_dir(args.results_dir, args.out)
    except ResultsFileError as exc:
        args.parser.exit(1, f"rimeo plot: error: {exc}\n")
    print("wrote " + ", ".join(str(p) for p in written))
    return 0
