"""Seconds for a full onion-sim run (20 sessions of 2 trajectories of length 3) per method.

Prints one JSON line per method: the total seconds of a run (sessions only, after a
warm-up that pays the one-time import of ``torch._dynamo`` by ``torch.optim``), the median
per-session seconds, the final LBA, and the paper's reported time to converge where it has
one (RIMEO 96.69 s, RIFOM 85.99 s, AIRL about 8 minutes on a Xeon E5-1603), with the ratio.

    python benchmarks/methods.py [--runs 3] [--methods all]
"""

from __future__ import annotations

import argparse
import json
import statistics

import torch

PAPER_SECONDS = {"rimeo": 96.69, "rifom": 85.99, "airl": 480.0}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--methods", default="all")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.optim.LBFGS([torch.zeros(1, requires_grad=True)])  # one-time import, not timed

    import rimeo_ppl.domains.onion_sorting as onion
    from rimeo_ppl.learners import METHODS, make_learner
    from rimeo_ppl.metrics import learned_behavior_accuracy

    methods = list(METHODS) if args.methods == "all" else args.methods.split(",")
    mdp, expert = onion.mdp(), onion.expert_policy()
    streams = []
    for r in range(args.runs):
        g = torch.Generator().manual_seed(10_007 * r + 17)
        streams.append([onion.simulate(2, 3, 0.3, g)[0] for _ in range(20)])
    for method in methods:
        totals, per_session, lba = [], [], []
        for r, stream in enumerate(streams):
            opts = {"reliability": onion.true_reliability(0.3)} if method == "robust-oracle" \
                else {}
            learner = make_learner(method, mdp, seed=r, **opts)
            secs = [learner.session(s).seconds for s in stream]
            totals.append(sum(secs))
            per_session += secs
            lba.append(learned_behavior_accuracy(learner.history[-1].policy, expert, mdp))
        row = {"bench": "onion-sim-run", "method": method, "runs": args.runs,
               "run_seconds_median": statistics.median(totals),
               "session_seconds_median": statistics.median(per_session),
               "final_lba_mean": sum(lba) / len(lba)}
        if method in PAPER_SECONDS:
            row["paper_seconds"] = PAPER_SECONDS[method]
            row["paper_over_ours"] = PAPER_SECONDS[method] / row["run_seconds_median"]
        print(json.dumps(row))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
