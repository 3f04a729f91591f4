"""Observation families on the onion-sorting PyBullet recordings (issue 19).

Each run (seed ``r``) records ``sessions x trajectories`` demonstrations of ``length``
steps (the experiment runner's ``onion-sorting`` data, cached on disk) and feeds the same
sessions to every variant: MLIRL, rimeo-ml with Eq. 6 (kernel scores), with the
asymmetric family (scores ignored or calibrated), and the asymmetric family with
``--labelled K`` labelled trajectories from a separate recording (seed 9999, disjoint
from the runs) given to ``calibrate`` before the first session.  The final policies are
scored by LBA against the expert and by ``evaluate_sorting`` (TP/FP/TN/FN pooled over
runs).  Prints one JSON object per run, then the table.

    python benchmarks/families.py --runs 8 [--labelled 10]
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np
import torch

from rimeo_ppl.experiments import experiment
from rimeo_ppl.experiments.runner import _data_stream, _evaluate, _first_step
from rimeo_ppl.learners import make_learner
from rimeo_ppl.metrics import learned_behavior_accuracy

VARIANTS = {
    "mlirl": ("mlirl", {}),
    "rimeo-ml eq6": ("rimeo-ml", {}),
    "rimeo-ml asymmetric": ("rimeo-ml", {"obs_model": "asymmetric"}),
    "rimeo-ml asymmetric calibrated": ("rimeo-ml", {"obs_model": "asymmetric",
                                                    "confidence_model": "calibrated"}),
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--labelled", type=int, default=10, help="labelled trajectories (0: none)")
    ap.add_argument("--variants", nargs="*", default=None)
    ap.add_argument("--em", type=int, default=1, help="em_iterations of rimeo-ml")
    ap.add_argument("--experiment", default="onion-sorting",
                    choices=["onion-sorting", "patrol-pybullet"])
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    spec = experiment(args.experiment, runs=args.runs)
    import importlib

    dom = importlib.import_module(spec.domain_name)
    recorded_demonstrations = importlib.import_module(
        f"{spec.domain_name}.recorded").recorded_demonstrations
    breach = spec.evaluate == "breach"

    mdp = dom.mdp()
    expert = _first_step(dom.expert_policy())
    variants = {k: v for k, v in VARIANTS.items()
                if args.variants is None or k in args.variants}
    labelled = None
    if args.labelled:
        labelled = recorded_demonstrations(args.labelled, spec.length, seed=9999)
        variants[f"rimeo-ml asymmetric + {args.labelled * spec.length} labelled"] = (
            "rimeo-ml", {"obs_model": "asymmetric", "_labelled": True})
    rows: dict[str, dict] = {k: {"lba": [], "TP": 0, "FP": 0, "TN": 0, "FN": 0, "seconds": 0.0,
                                 "breach": []} for k in [*variants, "expert"]}
    for run in range(args.first, args.first + args.runs):
        stream, _ = _data_stream(spec, dom, run)
        out = {"run": run}
        for name, (method, opts) in variants.items():
            opts = dict(opts)
            use_labels = opts.pop("_labelled", False)
            if method == "rimeo-ml" and args.em != 1:
                opts["em_iterations"] = args.em
            learner = make_learner(method, mdp, seed=spec.seed + run, horizon=spec.length,
                                   **opts)
            t0 = time.perf_counter()
            if use_labels:
                learner.calibrate(*labelled)
            for data in stream:
                res = learner.session(data)
            final = _first_step(res.policy).detach()
            rows[name]["seconds"] += time.perf_counter() - t0
            lba = learned_behavior_accuracy(final, expert, mdp)
            rows[name]["lba"].append(lba)
            ev = _evaluate(spec, final, run)
            if breach:
                rows[name]["breach"].append(ev["breach_success_rate"])
                out[name] = {"lba": round(lba, 4), "breach": ev["breach_success_rate"]}
            else:
                sort = ev["sorting"]
                for k in ("TP", "FP", "TN", "FN"):
                    rows[name][k] += int(sort[k])
                out[name] = {"lba": round(lba, 4), **{k: int(sort[k]) for k in ("TP", "FP",
                                                                                   "TN", "FN")}}
            if method == "rimeo-ml" and hasattr(learner, "current_model"):
                out[name]["model"] = repr(learner.current_model())
        ev = _evaluate(spec, expert, run)
        if breach:
            rows["expert"]["breach"].append(ev["breach_success_rate"])
        else:
            for k in ("TP", "FP", "TN", "FN"):
                rows["expert"][k] += int(ev["sorting"][k])
        rows["expert"]["lba"].append(1.0)
        print(json.dumps(out), flush=True)
    if breach:
        print(f"\n{spec.name}, runs {args.first}..{args.first + args.runs - 1}")
        print("| learner | LBA | breach success | s/run |\n|---|---|---|---|")
        for name, r in rows.items():
            lba, b = np.asarray(r["lba"]), np.asarray(r["breach"])
            print(f"| {name} | {lba.mean():.3f} | {b.mean():.3f} ± "
                  f"{b.std(ddof=1) if b.size > 1 else math.nan:.3f} "
                  f"| {r['seconds'] / max(1, lba.size):.1f} |")
        return 0
    print(f"\n{spec.name} recordings, runs {args.first}..{args.first + args.runs - 1} "
          f"({spec.sessions} sessions x {spec.trajectories} x {spec.length} steps)")
    print("| learner | LBA | runs with LBA 1 | TP | FP | TN | FN | precision | recall | s/run |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, r in rows.items():
        lba = np.asarray(r["lba"])
        prec = r["TP"] / max(1, r["TP"] + r["FP"])
        rec = r["TP"] / max(1, r["TP"] + r["FN"])
        sd = lba.std(ddof=1) if lba.size > 1 else math.nan
        print(f"| {name} | {lba.mean():.3f} ± {sd:.3f} | {int((lba > 0.999).sum())}/{lba.size} "
              f"| {r['TP']} | {r['FP']} | {r['TN']} | {r['FN']} | {prec:.3f} | {rec:.3f} "
              f"| {r['seconds'] / max(1, lba.size):.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
