"""Observation families on the PyBullet recordings (issue 19).

Each run (seed ``r``) is the experiment runner's data for ``--experiment`` (the
``onion-sorting`` or ``patrol-pybullet`` recordings, cached on disk), and the same
sessions go to every variant: MLIRL, and rimeo-ml with each observation family (Eq. 6
with kernel scores, the asymmetric family with scores ignored, the asymmetric family with
calibrated scores), each without and with ``--labelled K`` labelled trajectories of a
separate recording (seed 9999, disjoint from the runs) given to ``calibrate`` before the
first session -- so every pair of figures comes from one run.  The final policies are
scored by LBA against the expert and by the domain's evaluation (``evaluate_sorting``:
TP/FP/TN/FN pooled over runs; ``evaluate_breach``: success rate, on the most probable
actions as the runner does).  For each learned model the per-feature hit and false-alarm
rates it implies over the valid observations (``P(o_j = 1 | g_j)``, weighted by the run's
true pairs) are printed beside the rates counted on the run's ground truth: the families'
parameters are not these rates when the kernel is normalized.

Prints one JSON object per run, then the table; ``--json`` saves the summary and
``--figure`` draws LBA and precision/recall (or breach success) by family, without and
with the labelled steps.

    python benchmarks/families.py --runs 10 --labelled 10 \
        --figure docs/figures/families_onion-sorting.png
    python benchmarks/families.py --experiment patrol-pybullet --runs 30
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from rimeo_ppl.data import observed_batch
from rimeo_ppl.experiments import experiment
from rimeo_ppl.experiments.runner import _data_stream, _evaluate
from rimeo_ppl.learners import make_learner
from rimeo_ppl.metrics import first_step_policy as _first_step
from rimeo_ppl.metrics import learned_behavior_accuracy
from rimeo_ppl.models.observation import pair_obs_features

#: name -> (method, options); each rimeo-ml family also runs with the labelled steps.
FAMILIES = {
    "eq6, kernel scores": {},
    "asymmetric": {"obs_model": "asymmetric"},
    "asymmetric, calibrated scores": {"obs_model": "asymmetric",
                                      "confidence_model": "calibrated"},
}
LABELLED_SEED = 9999


def variants(labelled: int) -> dict[str, tuple[str, dict, bool]]:
    """``name -> (method, options, with labels)``, every learner at its defaults (with
    labels, a family other than Eq. 6 then has the uniform prior: rimeo-ml's
    ``prior_strength`` rule, ``docs/results.md``, issue 19)."""
    out = {"mlirl": ("mlirl", {}, False)}
    for name, opts in FAMILIES.items():
        out[name] = ("rimeo-ml", opts, False)
        if labelled:
            out[f"{name} + labels"] = ("rimeo-ml", opts, True)
    return out


def pair_visits(mdp, truth) -> torch.Tensor:
    """``[P]`` visits of each valid pair in ``truth``."""
    tb = observed_batch(mdp, truth, "truth")
    pairs = tb.pairs[tb.mask]
    return torch.zeros(mdp.num_pairs, dtype=mdp.dtype).index_add_(
        0, pairs, torch.ones(pairs.numel(), dtype=mdp.dtype))


def implied_rates(model, mdp, visits: torch.Tensor) -> tuple[list, list]:
    """Per feature ``P(o_j = 1 | g_j = 1)`` and ``P(o_j = 1 | g_j = 0)`` of ``model`` over
    the valid observations, averaged over the true pairs ``g`` with weights ``visits``."""
    psi = pair_obs_features(mdp)
    base = getattr(model, "base", model)  # a calibrated family: its P(o | g)
    log_p = base.log_prob(mdp, torch.arange(mdp.num_pairs))  # [o, g]
    expected_o = torch.softmax(log_p, 0).t() @ psi  # [g, M]: E[psi_j(o) | g]
    w1, w0 = visits[:, None] * psi, visits[:, None] * (1 - psi)
    hit = (w1 * expected_o).sum(0) / w1.sum(0).clamp_min(1e-12)
    fa = (w0 * expected_o).sum(0) / w0.sum(0).clamp_min(1e-12)
    return [round(float(x), 4) for x in hit], [round(float(x), 4) for x in fa]


def counted_rates(mdp, noisy, truth) -> tuple[list, list]:
    """The same rates counted on the recording (``noisy`` against ``truth``)."""
    psi = pair_obs_features(mdp)
    nb, tb = observed_batch(mdp, noisy, "noisy"), observed_batch(mdp, truth, "truth")
    po, pg = psi[nb.pairs[nb.mask]], psi[tb.pairs[tb.mask]]
    hit = (po * pg).sum(0) / pg.sum(0).clamp_min(1e-12)
    fa = (po * (1 - pg)).sum(0) / (1 - pg).sum(0).clamp_min(1e-12)
    return [round(float(x), 4) for x in hit], [round(float(x), 4) for x in fa]


def summarize(rows: dict[str, dict], breach: bool) -> list[dict]:
    out = []
    for name, r in rows.items():
        lba = np.asarray(r["lba"])
        row = {"variant": name, "runs": int(lba.size), "lba": float(lba.mean()),
               "lba_sd": float(lba.std(ddof=1)) if lba.size > 1 else math.nan,
               "runs_at_1": int((lba > 0.999).sum()),
               "seconds": r["seconds"] / max(1, lba.size)}
        if breach:
            b = np.asarray(r["breach"])
            row.update(breach=float(b.mean()),
                       breach_sd=float(b.std(ddof=1)) if b.size > 1 else math.nan)
        else:
            row.update({k: r[k] for k in ("TP", "FP", "TN", "FN")},
                       precision=r["TP"] / max(1, r["TP"] + r["FP"]),
                       recall=r["TP"] / max(1, r["TP"] + r["FN"]))
        if r["fa_gap"]:
            row["false_alarm_gap"] = float(np.mean(r["fa_gap"]))
        out.append(row)
    return out


def table(summary: list[dict], breach: bool) -> str:
    if breach:
        lines = ["| learner | LBA | breach success | s/run |", "|---|---|---|---|"]
        for r in summary:
            lines.append(f"| {r['variant']} | {r['lba']:.3f} ± {r['lba_sd']:.3f} | "
                         f"{r['breach']:.3f} ± {r['breach_sd']:.3f} | {r['seconds']:.1f} |")
        return "\n".join(lines)
    lines = ["| learner | LBA | runs at LBA 1 | TP | FP | TN | FN | precision | recall | "
             "mean abs false-alarm error | s/run |", "|---" * 11 + "|"]
    for r in summary:
        gap = f"{r['false_alarm_gap']:.4f}" if "false_alarm_gap" in r else "-"
        lines.append(f"| {r['variant']} | {r['lba']:.3f} ± {r['lba_sd']:.3f} | "
                     f"{r['runs_at_1']}/{r['runs']} | {r['TP']} | {r['FP']} | {r['TN']} | "
                     f"{r['FN']} | {r['precision']:.3f} | {r['recall']:.3f} | {gap} | "
                     f"{r['seconds']:.1f} |")
    return "\n".join(lines)


def figure(summary: list[dict], breach: bool, path: Path, title: str,
           labels: str = "labelled steps") -> None:
    """LBA and precision/recall (or breach success) by family, without and with labels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    at = {r["variant"]: r for r in summary}
    groups = [g for g in ("mlirl", *FAMILIES) if g in at or g + " + labels" in at]
    metrics = [("lba", "LBA")] + ([("breach", "breach success")] if breach else
                                  [("precision", "sorting precision"),
                                   ("recall", "sorting recall")])
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 3.6))
    axes = np.atleast_1d(axes)
    x = np.arange(len(groups))
    for ax, (key, label) in zip(axes, metrics):
        for k, (suffix, shade) in enumerate((("", "C0"), (" + labels", "C1"))):
            vals = [at[g + suffix][key] if g + suffix in at else np.nan for g in groups]
            ax.bar(x + (k - 0.5) * 0.38, vals, 0.38, color=shade,
                   label=f"+ {labels}" if suffix else "no labels")
        if "expert" in at and key != "lba":
            ax.axhline(at["expert"][key], color="k", ls="--", lw=1, label="expert")
        ax.set_xticks(x, [g.replace(", ", ",\n") for g in groups], fontsize=7)
        ax.set_ylim(0.5 if key != "breach" else 0.0, 1.01)
        ax.set_title(label, fontsize=9)
    axes[0].legend(fontsize=7, loc="lower left")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def summarize_log(args, spec) -> int:
    """The table of the per-run JSON lines in ``args.summarize``."""
    breach = spec.evaluate == "breach"
    rows: dict[str, dict] = {}
    runs = []
    for line in args.summarize.read_text().splitlines():
        if not line.startswith("{"):
            continue
        out = json.loads(line)
        runs.append(out["run"])
        for name, v in out.items():
            if not isinstance(v, dict) or "lba" not in v:
                continue
            r = rows.setdefault(name, {"lba": [], "TP": 0, "FP": 0, "TN": 0, "FN": 0,
                                       "seconds": math.nan, "breach": [], "fa_gap": []})
            r["lba"].append(v["lba"])
            if breach:
                r["breach"].append(v["breach"])
            else:
                for k in ("TP", "FP", "TN", "FN"):
                    r[k] += v[k]
            if "false_alarm" in v:
                r["fa_gap"].append(float(np.mean(np.abs(np.subtract(
                    v["false_alarm"], out["counted"]["false_alarm"])))))
    summary = summarize(rows, breach)
    title = (f"{spec.name} recordings, runs {min(runs)}..{max(runs)} ({len(runs)} runs; "
             f"{spec.sessions} sessions x {spec.trajectories} x {spec.length} steps; labels: "
             f"{labelled_legend(args, spec)})")
    return report(summary, breach, title, args, spec)


def report(summary: list[dict], breach: bool, title: str, args, spec) -> int:
    """Print the table; write ``--json`` and ``--figure`` if asked."""
    print(title)
    print(table(summary, breach))
    title = title.strip()
    if args.json is not None:
        args.json.write_text(json.dumps({"title": title, "rows": summary}, indent=1))
    if args.figure is not None:
        figure(summary, breach, args.figure, title, labelled_legend(args, spec))
    return 0


def labelled_legend(args, spec) -> str:
    return (f"{args.labelled * spec.length} labelled steps" if spec.evaluate != "breach" else
            f"{args.labelled} labelled segments (<= {spec.length} steps)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--labelled", type=int, default=10, help="labelled trajectories (0: none)")
    ap.add_argument("--variants", nargs="*", default=None)
    ap.add_argument("--em", type=int, default=1, help="em_iterations of rimeo-ml")
    ap.add_argument("--experiment", default="onion-sorting",
                    choices=["onion-sorting", "patrol-pybullet"])
    ap.add_argument("--json", type=Path, default=None, help="save the summary here")
    ap.add_argument("--figure", type=Path, default=None, help="draw the figure here (PNG)")
    ap.add_argument("--summarize", type=Path, default=None, help="instead of running: the "
                    "table (and --json, --figure) of the per-run lines of an earlier run's "
                    "output, e.g. of runs that finished before it was stopped")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    spec = experiment(args.experiment, runs=args.runs)
    if args.summarize is not None:
        return summarize_log(args, spec)
    dom = importlib.import_module(spec.domain_name)
    recorded = importlib.import_module(f"{spec.domain_name}.recorded").recorded_demonstrations
    breach = spec.evaluate == "breach"

    mdp = dom.mdp()
    expert = _first_step(dom.expert_policy())
    chosen = {k: v for k, v in variants(args.labelled).items()
              if args.variants is None or k in args.variants}
    labelled = recorded(args.labelled, spec.length, seed=LABELLED_SEED) if args.labelled \
        else None
    rows: dict[str, dict] = {k: {"lba": [], "TP": 0, "FP": 0, "TN": 0, "FN": 0,
                                 "seconds": 0.0, "breach": [], "fa_gap": []}
                             for k in [*chosen, "expert"]}
    for run in range(args.first, args.first + args.runs):
        stream, _ = _data_stream(spec, dom, run)
        noisy, truth = recorded(spec.sessions * spec.trajectories, spec.length,
                                seed=spec.seed + run)
        visits = pair_visits(mdp, truth)
        counted = counted_rates(mdp, noisy, truth)
        scored: dict[tuple, dict] = {}  # the evaluation of each distinct greedy policy

        def evaluate(policy, run=run, scored=scored):
            key = tuple(policy.argmax(-1).tolist())
            if key not in scored:
                scored[key] = _evaluate(spec, policy, run)
            return scored[key]

        out = {"run": run, "counted": {"hit": counted[0], "false_alarm": counted[1]}}
        for name, (method, opts, use_labels) in chosen.items():
            opts = dict(opts)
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
            lba = float(learned_behavior_accuracy(final, expert, mdp))
            rows[name]["lba"].append(lba)
            ev = evaluate(final)
            out[name] = {"lba": round(lba, 4)}
            if breach:
                rows[name]["breach"].append(ev["breach_success_rate"])
                out[name]["breach"] = ev["breach_success_rate"]
            else:
                for k in ("TP", "FP", "TN", "FN"):
                    rows[name][k] += int(ev["sorting"][k])
                    out[name][k] = int(ev["sorting"][k])
            if method == "rimeo-ml":
                hit, fa = implied_rates(learner.current_model(), mdp, visits)
                out[name].update(hit=hit, false_alarm=fa)
                rows[name]["fa_gap"].append(float(np.mean(np.abs(np.subtract(fa,
                                                                               counted[1])))))
        ev = evaluate(expert)
        if breach:
            rows["expert"]["breach"].append(ev["breach_success_rate"])
        else:
            for k in ("TP", "FP", "TN", "FN"):
                rows["expert"][k] += int(ev["sorting"][k])
        rows["expert"]["lba"].append(1.0)
        print(json.dumps(out), flush=True)
    summary = summarize(rows, breach)
    title = (f"{spec.name} recordings, runs {args.first}..{args.first + args.runs - 1} "
             f"({spec.sessions} sessions x {spec.trajectories} x {spec.length} steps; "
             f"labels: {labelled_legend(args, spec)})")
    return report(summary, breach, "\n" + title, args, spec)


if __name__ == "__main__":
    raise SystemExit(main())
