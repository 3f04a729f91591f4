"""Per-session cost of the incremental learners vs re-processing all data as one batch.

Prints JSON lines: for each method, the seconds of each of ``--sessions`` sessions (2
onion trajectories of length 3 each, the paper's session size), summary ratios (last
10 sessions / first 10), and what a non-incremental learner pays: the same pipeline
re-run on the cumulative data after every session (one fresh learner fed all data so
far as a single batch), timed at a few checkpoints.

    python benchmarks/sessions.py [--sessions 100] [--methods rimeo,rifom,rimeo-bayes]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sessions", type=int, default=100)
    ap.add_argument("--methods", default="rimeo,rifom,rimeo-bayes")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    # The first torch.optim optimizer of a process imports torch._dynamo (~1-2 s): a
    # one-time cost, not the learner's; pay it before timing.
    torch.optim.LBFGS([torch.zeros(1, requires_grad=True)])

    import rimeo_ppl.domains.onion_sorting as onion
    from rimeo_ppl.learners import make_learner

    mdp = onion.mdp()
    g = torch.Generator().manual_seed(args.seed)
    stream = [onion.simulate(2, 3, 0.3, g)[0] for _ in range(args.sessions)]
    for method in args.methods.split(","):
        learner = make_learner(method, mdp, seed=args.seed)
        secs = [learner.session(s).seconds for s in stream]
        k = min(10, len(secs) // 2) or 1
        first, last = statistics.median(secs[:k]), statistics.median(secs[-k:])
        print(json.dumps({"bench": "incremental", "method": method, "sessions": len(secs),
                          "total_s": sum(secs), "median_first_s": first,
                          "median_last_s": last, "last_over_first": last / first,
                          "per_session_s": [round(s, 5) for s in secs]}))
        checkpoints = sorted({1, len(stream) // 4, len(stream) // 2, len(stream)} - {0})
        batch = []
        for c in checkpoints:
            data = [t for s in stream[:c] for t in s]
            fresh = make_learner(method, mdp, seed=args.seed)
            t0 = time.perf_counter()
            fresh.session(data)
            batch.append({"sessions_so_far": c, "trajectories": len(data),
                          "seconds": time.perf_counter() - t0})
        print(json.dumps({"bench": "batch", "method": method, "checkpoints": batch,
                          "batch_over_incremental_at_end": batch[-1]["seconds"] / last}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
