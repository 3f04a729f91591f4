"""The noise sweep of issue 10: final LBA and KL against the perception noise, per method.

Runs (or resumes) ``rimeo sweep EXPERIMENT --grid noise=...`` with the eight methods, then
adds the noise-free ceiling -- MLIRL on the same runs' *ground truth* -- and writes:

* one JSON line per (noise, method) to stdout: mean final LBA and KL with 95% Student-t
  bands over runs, and ``separated`` (rimeo-ml's LBA band above the method's);
* ``docs/figures/noise_sweep_<experiment>_{lba,kl}.png`` (the sweep's own figures);
* the table in ``docs/results.md`` between ``<!-- noise-sweep:<experiment> -->`` markers.

    python benchmarks/noise_sweep.py onion-sim --out runs/noise-onion [--runs 50]
    python benchmarks/noise_sweep.py patrol-sim --out runs/noise-patrol --runs 20

``--methods`` runs a subset of the methods (the table then has only those).  ``--outside``
instead checks perception that no observation family contains (:func:`outside_family`):
the same simulated ground truth seen through a camera that either confuses each pair with
one specific wrong pair (``confusion``: all features wrong together, a state-dependent
error no per-feature family has) or repeats the previous step's observed pair
(``frozen``: a lagging frame, correlated over time, outside every per-step model
``P(o_t | g_t)``), at each rate of ``--rates``, without confidence scores.  Final LBA per
method goes to stdout and to ``docs/results.md`` between ``<!-- outside-family -->``
markers:

    python benchmarks/noise_sweep.py onion-sim --outside confusion,frozen --runs 20
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
from pathlib import Path

import numpy as np
import torch

METHODS = ("rimeo-ml", "rimeo", "rimeo-bayes", "mlirl", "i2rl", "airl", "robust-oracle",
           "rimeo-ml-oracle")
NOISE_BLIND = ("mlirl", "i2rl", "airl")
NOISES = (0.0, 0.1, 0.2, 0.3, 0.4, 0.45)
#: Methods of the outside-family check: name -> (method, options).
OUTSIDE_METHODS = {"mlirl": ("mlirl", {}), "rimeo-ml": ("rimeo-ml", {}),
                   "rimeo-ml asymmetric": ("rimeo-ml", {"obs_model": "asymmetric"})}
OUTSIDE_RATES = (0.2, 0.4)
ROOT = Path(__file__).resolve().parents[1]


def ground_truth_ceiling(experiment: str, noise: float, runs: int) -> np.ndarray:
    """Final LBA of MLIRL fed each run's ground-truth sessions, per run."""
    from rimeo_ppl.experiments import experiment as named
    from rimeo_ppl.experiments.runner import _data_stream, _load_domain
    from rimeo_ppl.learners import make_learner
    from rimeo_ppl.metrics import first_step_policy as _first_step
    from rimeo_ppl.metrics import learned_behavior_accuracy

    spec = named(experiment, noise=noise)
    dom = _load_domain(spec.domain)
    mdp, expert = dom.mdp(), _first_step(dom.expert_policy())
    out = []
    for run in range(runs):
        stream, _ = _data_stream(spec, dom, run, ground_truth=True)
        learner = make_learner("mlirl", mdp, seed=spec.seed + run, horizon=spec.length)
        for data in stream:
            res = learner.session(data)
        out.append(learned_behavior_accuracy(_first_step(res.policy), expert, mdp))
    return np.asarray(out)


def confusion_map(mdp, seed: int = 0) -> torch.Tensor:
    """``[P]``: for each valid pair one specific other valid pair (drawn once from
    ``seed``, independent of the runs)."""
    P = mdp.num_pairs
    gen = torch.Generator().manual_seed(seed)
    shift = torch.randint(1, P, (P,), generator=gen)
    return (torch.arange(P) + shift) % P


def outside_observations(mdp, truth, kind: str, rate: float, gen: torch.Generator,
                         target: torch.Tensor) -> list:
    """``truth`` seen through a perception outside every family (module docs), no scores."""
    from rimeo_ppl.data import NoisyTrajectory

    index = torch.full((mdp.num_states, mdp.num_actions), -1, dtype=torch.long)
    index[mdp.valid_pairs[:, 0], mdp.valid_pairs[:, 1]] = torch.arange(mdp.num_pairs)
    out = []
    for traj in truth:
        g = index[traj.states, traj.actions]
        hit = torch.rand(len(g), generator=gen, dtype=torch.float64) < rate
        if kind == "confusion":
            o = torch.where(hit, target[g], g)
        elif kind == "frozen":  # a lagging frame repeats the previous observed pair
            o = g.clone()
            for t in range(1, len(g)):
                if hit[t]:
                    o[t] = o[t - 1]
        else:
            raise ValueError(f"unknown outside-family perception {kind!r}")
        pairs = mdp.valid_pairs[o]
        out.append(NoisyTrajectory(pairs[:, 0], pairs[:, 1]))
    return out


def outside_family(experiment: str, kind: str, rates, runs: int) -> list[dict]:
    """Final LBA of :data:`OUTSIDE_METHODS` on ``experiment``'s simulated ground truth seen
    through the ``kind`` perception at each rate (the same truth and noise for every
    method within a run)."""
    from rimeo_ppl.experiments import experiment as named
    from rimeo_ppl.experiments.runner import _data_stream, _load_domain
    from rimeo_ppl.learners import make_learner
    from rimeo_ppl.metrics import first_step_policy as _first_step
    from rimeo_ppl.metrics import learned_behavior_accuracy

    spec = named(experiment, noise=0.0)
    dom = _load_domain(spec.domain)
    mdp, expert = dom.mdp(), _first_step(dom.expert_policy())
    target = confusion_map(mdp)
    rows = []
    for rate in rates:
        lba: dict[str, list[float]] = {m: [] for m in OUTSIDE_METHODS}
        for run in range(runs):
            truth, _ = _data_stream(spec, dom, run, ground_truth=True)
            gen = torch.Generator().manual_seed(7919 * (spec.seed + run) + 3)
            stream = [outside_observations(mdp, s, kind, rate, gen, target) for s in truth]
            for name, (method, opts) in OUTSIDE_METHODS.items():
                learner = make_learner(method, mdp, seed=spec.seed + run,
                                       horizon=spec.length, **opts)
                for data in stream:
                    res = learner.session(data)
                lba[name].append(float(learned_behavior_accuracy(_first_step(res.policy),
                                                                 expert, mdp)))
        for name, values in lba.items():
            mean, half = band(np.asarray(values))
            rows.append({"experiment": experiment, "perception": kind, "rate": rate,
                         "method": name, "runs": runs, "lba": round(mean, 4),
                         "lba_ci": round(half, 4)})
    return rows


def outside_markdown(rows: list[dict]) -> str:
    cols = list(dict.fromkeys((r["perception"], r["rate"]) for r in rows))
    at = {(r["method"], r["perception"], r["rate"]): r for r in rows}
    lines = ["| method | " + " | ".join(f"{k} {q:g}" for k, q in cols) + " |",
             "|---" * (len(cols) + 1) + "|"]
    for m in dict.fromkeys(r["method"] for r in rows):
        cells = [f"{at[m, k, q]['lba']:.3f} ± {at[m, k, q]['lba_ci']:.3f}" for k, q in cols]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    runs = sorted({r["runs"] for r in rows})
    lines += ["", f"Final LBA, mean ± 95% Student-t half-width over {'/'.join(map(str, runs))} "
              "runs, no confidence scores (rimeo-ml: Eq. 6; rimeo-ml asymmetric: the "
              "asymmetric family)."]
    return "\n".join(lines)


def band(values: np.ndarray) -> tuple[float, float]:
    """Mean and 95% Student-t half-width."""
    from rimeo_ppl.experiments.summary import mean_ci

    mean, half = mean_ci(np.asarray(values, dtype=np.float64)[:, None])
    return float(mean[0]), float(half[0])


def summarize(sweep: Path, ceilings: dict[float, np.ndarray],
              methods: tuple[str, ...] = METHODS) -> list[dict]:
    from rimeo_ppl.experiments.results import read_sweep_csv
    from rimeo_ppl.experiments.summary import final_values

    _, cols = read_sweep_csv(sweep / "results.csv")
    rows = []
    for noise in sorted({float(x) for x in cols["noise"]}):
        at = np.array([float(x) == noise for x in cols["noise"]])
        lba = {m: final_values(cols, at & (cols["method"] == m), "lba") for m in methods}
        kl = {m: final_values(cols, at & (cols["method"] == m), "kl") for m in methods}
        ml = lba.get("rimeo-ml", np.zeros(0))
        ml_mean, ml_half = band(ml) if ml.size > 1 else (np.nan, 0)
        for m in methods:
            if lba[m].size < 2:
                continue
            mean, half = band(lba[m])
            row = {"noise": noise, "method": m, "runs": int(lba[m].size),
                   "lba": round(mean, 4), "lba_ci": round(half, 4)}
            if kl[m].size > 1:
                row["kl"], row["kl_ci"] = (round(v, 4) for v in band(kl[m]))
            if m in NOISE_BLIND:
                row["separated"] = bool(ml_mean - ml_half > mean + half)
            rows.append(row)
        if noise in ceilings:
            mean, half = band(ceilings[noise])
            rows.append({"noise": noise, "method": "mlirl on ground truth",
                         "runs": int(ceilings[noise].size), "lba": round(mean, 4),
                         "lba_ci": round(half, 4)})
    return rows


def markdown(rows: list[dict]) -> str:
    noises = sorted({r["noise"] for r in rows})
    methods = list(dict.fromkeys(r["method"] for r in rows))
    at = {(r["method"], r["noise"]): r for r in rows}
    head = "| method | " + " | ".join(f"noise {n:g}" for n in noises) + " |"
    lines = [head, "|---" * (len(noises) + 1) + "|"]
    for m in methods:
        cells = []
        for n in noises:
            r = at.get((m, n))
            if r is None:
                cells.append("-")
                continue
            cell = f"{r['lba']:.3f} ± {r['lba_ci']:.3f}"
            if "kl" in r:
                cell += f" (KL {r['kl']:.2f})"
            if r.get("separated"):
                cell += " †"
            cells.append(cell)
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    runs = sorted({r["runs"] for r in rows})
    lines.append("")
    lines.append(f"Final LBA, mean ± 95% Student-t half-width over {'/'.join(map(str, runs))} "
                 "runs (final KL(P || P*) in brackets); † marks a noise-blind method whose "
                 "band lies entirely below rimeo-ml's.")
    return "\n".join(lines)


def update_results(experiment: str, table: str, command: str, tag: str = "noise-sweep",
                   title: str | None = None, figures: bool = True) -> None:
    path = ROOT / "docs" / "results.md"
    text = path.read_text()
    begin, end = f"<!-- {tag}:{experiment} -->", f"<!-- /{tag}:{experiment} -->"
    art = (f"![LBA vs noise](figures/noise_sweep_{experiment}_lba.png)\n"
           f"![KL vs noise](figures/noise_sweep_{experiment}_kl.png)\n\n") if figures else ""
    block = (f"{begin}\n## {title or 'Noise sweep: ' + experiment}\n\n{table}\n\n{art}"
             f"Reproduce: `{command}`.\n{end}")
    if begin in text:
        text = re.sub(re.escape(begin) + r".*?" + re.escape(end), lambda _: block, text,
                      flags=re.S)
    else:
        text = text.rstrip() + f"\n\n{block}\n"
    path.write_text(text)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("experiment", choices=("onion-sim", "patrol-sim"))
    ap.add_argument("--out", help="the sweep folder (resumed if present; required "
                    "without --outside)")
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--no-docs", action="store_true", help="do not touch docs/")
    ap.add_argument("--methods", default=",".join(METHODS), help="comma-separated subset")
    ap.add_argument("--outside", default=None, help="comma-separated outside-family "
                    "perceptions (confusion, frozen) instead of the sweep")
    ap.add_argument("--rates", default=",".join(f"{q:g}" for q in OUTSIDE_RATES))
    args = ap.parse_args(argv)
    if args.outside:
        rows = [row for kind in args.outside.split(",") for row in outside_family(
            args.experiment, kind, [float(q) for q in args.rates.split(",")], args.runs)]
        for row in rows:
            print(json.dumps(row))
        if not args.no_docs:
            command = (f"python benchmarks/noise_sweep.py {args.experiment} --outside "
                       f"{args.outside} --rates {args.rates} --runs {args.runs}")
            update_results(args.experiment, outside_markdown(rows), command,
                           tag="outside-family",
                           title=f"Perception outside every family: {args.experiment}",
                           figures=False)
        return 0
    if not args.out:
        ap.error("--out is required for the sweep")
    methods = tuple(m for m in args.methods.split(",") if m)

    from rimeo_ppl.cli import main as rimeo

    sweep_args = ["sweep", args.experiment, "--grid",
                  "noise=" + ",".join(f"{n:g}" for n in NOISES), "--methods", ",".join(methods),
                  "--runs", str(args.runs), "--jobs", str(args.jobs), "--no-progress",
                  "--out", args.out]
    code = rimeo(sweep_args)
    if code:
        return code
    out = Path(args.out)
    cache = out / "ground_truth_ceiling.json"
    known = json.loads(cache.read_text()) if cache.exists() else {}
    ceilings = {}
    for noise in NOISES:
        key = f"{noise:g}"
        if len(known.get(key, [])) != args.runs:
            known[key] = ground_truth_ceiling(args.experiment, noise, args.runs).tolist()
            cache.write_text(json.dumps(known))
        ceilings[noise] = np.asarray(known[key])
    rows = summarize(out, ceilings, methods)
    for row in rows:
        print(json.dumps({"experiment": args.experiment, **row}))
    if not args.no_docs:
        figures = ROOT / "docs" / "figures"
        for metric in ("lba", "kl"):
            src = out / f"final_{metric}_vs_noise.png"
            if src.exists():
                shutil.copyfile(src, figures / f"noise_sweep_{args.experiment}_{metric}.png")
        command = (f"python benchmarks/noise_sweep.py {args.experiment} --out DIR "
                   f"--runs {args.runs}" + ("" if methods == METHODS else
                                            f" --methods {','.join(methods)}"))
        update_results(args.experiment, markdown(rows), command)
    return 0


if __name__ == "__main__":
    sys.exit(main())
