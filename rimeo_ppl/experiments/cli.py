"""``rimeo experiment NAME [--methods ...] [--runs R] ...`` (also ``python -m rimeo_ppl``)."""

from __future__ import annotations

import argparse

from . import EXPERIMENTS, experiment, format_summary, run_experiment

__all__ = ["add_experiment_parser"]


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


def _positive(text: str) -> int:
    v = int(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return v


def add_experiment_parser(sub) -> None:
    p = sub.add_parser("experiment", help="run a named experiment (the paper's figures)")
    p.add_argument("name", choices=sorted(EXPERIMENTS))
    p.add_argument("--methods", type=_methods, default=None,
                   help="comma-separated method keys, or 'all'")
    p.add_argument("--runs", type=_positive, default=None)
    p.add_argument("--sessions", type=_positive, default=None)
    p.add_argument("--trajectories", type=_positive, default=None)
    p.add_argument("--length", type=_positive, default=None)
    p.add_argument("--noise", type=float, default=None)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--jobs", type=_positive, default=1)
    p.add_argument("--out", default=None, help="output folder (default runs/NAME)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_cmd_experiment)


def _cmd_experiment(args) -> int:
    spec = experiment(args.name, methods=args.methods, runs=args.runs, sessions=args.sessions,
                      trajectories=args.trajectories, length=args.length, noise=args.noise,
                      seed=args.seed)
    out = args.out or f"runs/{spec.name}"
    results = run_experiment(spec, out, jobs=args.jobs, progress=not args.no_progress)
    print(format_summary(results))
    print(f"wrote {out}/results.json, {out}/kl.png, {out}/lba.png")
    return 0
