"""The ``rimeo`` command line: ``rimeo demo``, ``rimeo experiment NAME ...``, ``rimeo report``."""

from __future__ import annotations

import argparse
import sys
import time

import torch

__all__ = ["main", "planning_demo"]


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
    demos = mdp.rollout(expert, 200, 30, generator=g)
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
        "lba_vs_optimal": learned_behavior_accuracy(res.policy, optimal_policy(mdp, theta)),
    }


def _cmd_demo(args) -> int:
    try:
        from .experiments import run_demo
    except ImportError:
        run_demo = None
    if run_demo is not None:
        return run_demo(out=args.out, jobs=args.jobs)
    report = planning_demo()
    print("rimeo_ppl demo: plan and recover a reward on a 4x4 gridworld")
    for k, v in report.items():
        print(f"  {k:>26}: {v}")
    return 0


def _cmd_report(args) -> int:
    from .experiments.report import write_report

    print(f"wrote {write_report(args.runs_dir, args.out)}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="rimeo", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("demo", help="run the main job on built-in defaults")
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--jobs", type=int, default=2)
    p.set_defaults(func=_cmd_demo)
    try:
        from .experiments.cli import add_experiment_parser
    except ImportError:
        add_experiment_parser = None
    if add_experiment_parser is not None:
        add_experiment_parser(sub)
    p = sub.add_parser("report", help="write docs/results.md from experiment result files")
    p.add_argument("--runs-dir", default="runs")
    p.add_argument("--out", default="docs/results.md")
    p.set_defaults(func=_cmd_report)
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
