"""Which observation family does the evidence pick? (issue 19)

For each run of a recorded experiment, rimeo-ml learns from the run's sessions once per
family (Eq. 6, asymmetric, pair confusion; scores not read, so that every family's
evidence is of the same data), then ``learner.score`` gives the held-out marginal
log-likelihood per observed step of the domain's labelled calibration recording (its
observations only; seeds disjoint from the runs').  The family with the highest mean
evidence is the one the data pick.  Prints JSON lines, then a markdown table.

    python benchmarks/evidence.py --experiment onion-sorting --runs 5
    python benchmarks/evidence.py --experiment patrol-pybullet --runs 5
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import torch

from rimeo_ppl.experiments import experiment
from rimeo_ppl.experiments.runner import _data_stream
from rimeo_ppl.experiments.spec import load_domain
from rimeo_ppl.learners import make_learner

FAMILIES = ("eq6", "asymmetric", "confusion")


def run_scores(spec, dom, run: int, held_out: int) -> dict[str, float]:
    """``family -> held-out evidence per observed step`` for one run."""
    stream, _ = _data_stream(spec, dom, run)
    noisy, _ = dom.problem().labelled(held_out, spec.seed + run, data="recorded")
    out = {}
    for name in FAMILIES:
        learner = make_learner("rimeo-ml", dom.mdp(), seed=run, obs_model=name,
                               confidence_model="none")
        for session in stream:
            learner.session(session)
        out[name] = learner.score(noisy)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--experiment", default="onion-sorting")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--held-out", type=int, default=20,
                    help="held-out labelled-recording trajectories per run")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    spec = experiment(args.experiment, runs=args.runs)
    dom = load_domain(spec.domain)
    per_run = []
    for run in range(args.runs):
        scores = run_scores(spec, dom, run, args.held_out)
        per_run.append(scores)
        print(json.dumps({"bench": "evidence", "experiment": args.experiment, "run": run,
                          "evidence_per_step": scores, "picked": max(scores, key=scores.get)}),
              flush=True)
    print(f"\n{args.experiment}, {args.runs} runs, held-out evidence per observed step "
          f"({args.held_out} trajectories of the labelled recording per run):\n")
    print("| family | evidence per step | runs where it is best |\n|---|---|---|")
    for name in FAMILIES:
        v = np.array([r[name] for r in per_run])
        best = sum(max(r, key=r.get) == name for r in per_run)
        sd = v.std(ddof=1) if v.size > 1 else math.nan
        print(f"| {name} | {v.mean():.4f} ± {sd:.4f} | {best}/{len(per_run)} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
