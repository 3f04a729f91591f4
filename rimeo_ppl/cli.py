"""The ``rimeo`` command line: ``rimeo demo``, ``rimeo experiment NAME ...``, ``rimeo sweep
NAME --grid KEY=V1,V2 ...``, ``rimeo plot RESULTS_DIR``, ``rimeo report``."""

from __future__ import annotations

import argparse
import sys
import time

import torch

__all__ = ["build_parser", "main", "planning_demo"]


def planning_demo(seed: int = 0) -> dict:
    """Plan on a small built-in gridworld and recover its reward with MaxEnt IRL."""
    from .irl import maxent_irl
    from .mdp import TabularMDP
    from .metrics import learned_behavior_accuracy
    from .planning import feature_expectations, optimal_policy, soft_policy

    g = torch.Generator().manual_seed(seed)
    # A 4x4 gridworld, 4 actions (N, E, S, W), 0.9 success; one-hot state features.
    n = 4
    S, A = n * n, 4
    T = torch.zeros(S, A, S, dtype=torch.float64)
    moves = [(-1, 0), (0, 1), (1, 0), (0, -1)]
    for s in range(S):
        r, c = divmod(s, n)
        for a, (dr, dc) in enumerate(moves):
            rr, cc = min(max(r + dr, 0), n - 1), min(max(c + dc, 0), n - 1)
            T[s, a, rr * n + cc] += 0.9
            T[s, a, s] += 0.1
    phi = torch.eye(S, dtype=torch.float64)[:, None, :].expand(S, A, S).clone()
    mdp = TabularMDP(T, phi, torch.full((S,), 1.0 / S, dtype=torch.float64), 0.9)
    theta = torch.randn(S, generator=g, dtype=torch.float64)
    expert = soft_policy(mdp, theta)
    demos = mdp.rollout(expert, 200, 30, seed=g)
    t0 = time.perf_counter()
    res = maxent_irl(mdp, demos, l2=1e-3)
    secs = time.perf_counter() - t0
    mu_true = feature_expectations(mdp, expert)
    return {
        "mdp": repr(mdp),
        "irl_seconds": secs,
        "irl_iterations": res.iterations,
        "feature_matching_error": res.error,
        "feature_error_vs_expert": float((res.feature_expectations - mu_true).abs().max()),
        "lba_vs_optimal": float(learned_behavior_accuracy(res.policy,
                                                         optimal_policy(mdp, theta))),
    }


def _cmd_demo(args) -> int:
    try:
        from .experiments import run_demo
    except ImportError:
        run_demo = None
    if run_demo is not None:
        from .experiments.cli import check_out, output_error
        from .experiments.schedule import Interrupted, OutputFolderError, RunsFailedError

        check_out(args, args.out)
        try:
            return run_demo(out=args.out, jobs=args.jobs)
        except OutputFolderError as exc:
            output_error(args, exc)
        except RunsFailedError as exc:
            args.parser.exit(1, f"rimeo demo: error: {exc}\n")
        except Interrupted as exc:
            args.parser.exit(130, f"\nrimeo demo: {exc}\n")
    report = planning_demo()
    print("rimeo_ppl demo: plan and recover a reward on a 4x4 gridworld")
    for k, v in report.items():
        print(f"  {k:>26}: {v}")
    return 0


def _cmd_report(args) -> int:
    from pathlib import Path

    from .experiments.cli import check_out
    from .experiments.report import ReportError, render_report, write_report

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


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = argparse.ArgumentParser(prog="rimeo", description=__doc__)
    parser.add_argument("--version", action="version", version=f"rimeo_ppl {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser("demo", help="run the main job on built-in defaults",
                       description="onion-sim (Fig. 3 left) at a size that finishes in "
                                   "about a minute")
    from .experiments.cli import positive_int

    p.add_argument("--out", default="runs/demo", metavar="DIR",
                   help="output folder (default: runs/demo)")
    p.add_argument("--jobs", type=positive_int, default=2,
                   help="worker processes (default: 2)")
    p.set_defaults(func=_cmd_demo, parser=p)
    from .experiments.cli import add_experiment_parser, add_plot_parser, add_sweep_parser

    add_experiment_parser(sub)
    add_sweep_parser(sub)
    add_plot_parser(sub)
    p = sub.add_parser("report", help="write a results report from experiment result files",
                       description="Tables and figures of every results.json found under "
                                   "--runs-dir, beside the paper's numbers.")
    p.add_argument("--runs-dir", default="runs", metavar="DIR",
                   help="searched at any depth for results.json (default: runs)")
    p.add_argument("--out", default=None, metavar="FILE|-",
                   help="the markdown report; figures go to figures/ beside it; '-' "
                        "prints it (default: RUNS_DIR/results.md, next to the runs)")
    p.set_defaults(func=_cmd_report, parser=p)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
