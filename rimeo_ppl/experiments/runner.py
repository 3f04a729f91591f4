"""Experiment runner: many independent runs of several methods, in parallel, to JSON + PNG.

An experiment is a :class:`ExperimentSpec`: a domain (MDP, expert, true reliabilities and
a data source) plus session sizes.  Each *run* draws its own data stream (seeded by the
run index) and feeds the *same* sessions to every method, so methods are compared on
identical data.  Runs go to ``jobs`` worker processes with a progress bar.

Output (``out/``): ``results.json`` with
``{"experiment", "config", "methods": {METHOD: {"kl", "lba", "seconds", "log_likelihood"}}}``
(each a list over runs of lists over sessions; ``kl`` is ``null`` for methods that learn
no observation model), ``kl.png`` and ``lba.png`` (mean and 95% band over runs per
session), and a summary table printed to the terminal.

Evaluations of the final policy (``ExperimentSpec.evaluate``), after the last session of
each run: ``"sorting"`` runs the domain's ``evaluate_sorting`` on every method's final
policy and on the expert's (``methods[M]["sorting"]`` and ``expert["sorting"]``: a list
over runs of ``SortingResult.to_dict()``; the pooled table goes to ``sorting.json``,
``{"experiment", "runs", "rows": {M: {"TP", "FP", "TN", "FN", "precision", "recall"}}}``,
and ``sorting.csv``); ``"breach"`` runs ``evaluate_breach`` (``methods[M]
["breach_success_rate"]``, ``expert["breach_success_rate"]``: lists over runs, and the
full results under ``"breach"``).  ``evaluate_options`` are passed on (e.g.
``{"collections": 1}``), plus ``seed = spec.seed + run``.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from ..data import atomic_write

__all__ = [
    "EVALUATIONS",
    "ExperimentSpec",
    "format_summary",
    "plot_results",
    "run_experiment",
    "sorting_table",
    "summarize",
    "write_sorting_table",
]


@dataclass
class ExperimentSpec:
    """What an experiment runs.

    Attributes:
        name: the experiment key (``onion-sim``, ``patrol-sim``, ...).
        domain: importable module path of the domain (``rimeo_ppl.domains.onion_sorting``).
        methods: method keys (see :func:`rimeo_ppl.learners.make_learner`).
        runs, sessions, trajectories, length: sizes (trajectories per session, steps each).
        noise: the synthetic perception noise passed to the domain's ``simulate``.
        seed: base seed; run ``r`` uses ``seed + r``.
        data: ``"sim"`` (the domain's synthetic noise) or ``"recorded"`` (a domain's
            ``recorded_sessions`` hook, e.g. PyBullet demonstrations; the reference
            ``P(psi)`` for KL and the robust oracle is then the domain's
            ``recorded_reliability`` if it has one, else ``true_reliability(noise)``).
        learner_options: keyword arguments for every learner.
        evaluate: ``None``, ``"sorting"`` or ``"breach"``: evaluate each method's final
            policy (and the expert's) in the domain's simulation (module docstring).
        evaluate_options: keyword arguments for the evaluation function.
    """

    name: str
    domain: str
    methods: Sequence[str]
    runs: int
    sessions: int
    trajectories: int
    length: int
    noise: float = 0.3
    seed: int = 0
    data: str = "sim"
    learner_options: dict = field(default_factory=dict)
    evaluate: str | None = None
    evaluate_options: dict = field(default_factory=dict)


#: ``ExperimentSpec.evaluate`` -> (function in the domain's ``sim`` module, result key).
EVALUATIONS = {"sorting": ("evaluate_sorting", "sorting"),
               "breach": ("evaluate_breach", "breach")}


def _evaluate(spec: ExperimentSpec, dom, policy, run: int) -> dict:
    """Score a final policy with the domain's simulation (``spec.evaluate``)."""
    import importlib

    fn_name, key = EVALUATIONS[spec.evaluate]
    fn = getattr(importlib.import_module(f"{spec.domain}.sim"), fn_name)
    if spec.evaluate == "breach":
        # The learner predicts the patroller by the learned policy's most probable action
        # (lowest index on ties): a soft policy spreads the predicted patrol so widely that
        # no timed path stays under the planner's risk threshold, whatever was learned.
        policy = torch.nn.functional.one_hot(policy.argmax(-1), policy.shape[-1]).to(
            policy.dtype)
    res = fn(policy, **{"seed": spec.seed + run, **spec.evaluate_options})
    out = {key: res.to_dict()}
    if spec.evaluate == "breach":
        out["breach_success_rate"] = res.success_rate
    return out


def _load_domain(path: str):
    import importlib

    return importlib.import_module(path)


def _run_one(args: tuple[ExperimentSpec, int]) -> dict[str, dict[str, list]]:
    """One run: draw the data stream, feed every method, score each session."""
    spec, run = args
    torch.set_num_threads(1)
    _warm_up()
    from ..learners import make_learner
    from ..metrics import kl_reliability, learned_behavior_accuracy

    dom = _load_domain(spec.domain)
    mdp = dom.mdp()
    expert = dom.expert_policy()
    p_true = dom.true_reliability(spec.noise)
    gen = torch.Generator().manual_seed(10_007 * (spec.seed + run) + 17)
    if spec.data == "sim":
        stream = [dom.simulate(spec.trajectories, spec.length, spec.noise, gen)[0]
                  for _ in range(spec.sessions)]
    elif spec.data == "recorded":
        stream = dom.recorded_sessions(spec.sessions, spec.trajectories, spec.length,
                                       seed=spec.seed + run)
        if hasattr(dom, "recorded_reliability"):  # the recording's own reference P(psi)
            p_true = dom.recorded_reliability(spec.sessions, spec.trajectories, spec.length,
                                              seed=spec.seed + run)
    else:
        raise ValueError(f"unknown data source {spec.data!r}")
    if spec.evaluate is not None and spec.evaluate not in EVALUATIONS:
        raise ValueError(f"unknown evaluation {spec.evaluate!r}")
    out: dict[str, dict[str, list]] = {}
    for method in spec.methods:
        # Every learner plans over the experiment's trajectory length: recorded data (patrol's
        # in-view segments) can be shorter in some sessions than in later ones, so the
        # horizon is not left to the first session to fix.
        options = {"horizon": spec.length, **spec.learner_options}
        if method == "robust-oracle":  # the oracle baseline is given the true P(psi)
            options["reliability"] = p_true
        learner = make_learner(method, mdp, seed=spec.seed + run, **options)
        rec: dict[str, list] = {"kl": [], "lba": [], "seconds": [], "log_likelihood": []}
        for data in stream:
            res = learner.session(data)
            rel = res.reliability
            rec["kl"].append(None if rel is None else kl_reliability(p_true, rel))
            rec["lba"].append(learned_behavior_accuracy(res.policy, expert, mdp))
            rec["seconds"].append(res.seconds)
            rec["log_likelihood"].append(res.log_likelihood)
        if spec.evaluate is not None:
            rec.update(_evaluate(spec, dom, res.policy, run))
        out[method] = rec
    if spec.evaluate is not None:
        out[_EXPERT] = _evaluate(spec, dom, expert, run)
    return out


_EXPERT = "_expert"
_EXTRA_KEYS = ("sorting", "breach", "breach_success_rate")


def _warm_up() -> None:
    """Pay one-time costs before timing sessions: the first ``torch.optim`` optimizer in a
    process imports ``torch._dynamo`` (about 1-2 s), which is not the learner's work."""
    torch.optim.LBFGS([torch.zeros(1, requires_grad=True)])


def run_experiment(spec: ExperimentSpec, out: str | os.PathLike | None = None, *,
                   jobs: int = 1, progress: bool = True,
                   plots: bool = True) -> dict[str, Any]:
    """Run ``spec`` and (if ``out``) write ``results.json``, ``kl.png`` and ``lba.png``."""
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    tasks = [(spec, r) for r in range(spec.runs)]
    per_run: list[dict] = []
    bar = tqdm(total=spec.runs, desc=spec.name, unit="run", disable=not progress)
    if jobs > 1 and spec.runs > 1:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        with ctx.Pool(processes=min(jobs, spec.runs)) as pool:
            for res in pool.imap(_run_one, tasks):
                per_run.append(res)
                bar.update(1)
    else:
        for task in tasks:
            per_run.append(_run_one(task))
            bar.update(1)
    bar.close()
    methods = {m: {k: [r[m][k] for r in per_run] for k in ("kl", "lba", "seconds",
                                                           "log_likelihood")}
               for m in spec.methods}
    for m in methods.values():
        if all(v is None for run in m["kl"] for v in run):
            m["kl"] = None
    for m in spec.methods:
        for k in _EXTRA_KEYS:
            if k in per_run[0][m]:
                methods[m][k] = [r[m][k] for r in per_run]
    config = asdict(spec)
    config["methods"] = list(spec.methods)
    results = {"experiment": spec.name, "config": config, "methods": methods,
               "wall_seconds": time.perf_counter() - t0}
    if spec.evaluate is not None:
        results["expert"] = {k: [r[_EXPERT][k] for r in per_run]
                             for k in _EXTRA_KEYS if k in per_run[0][_EXPERT]}
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        _write_json(out / "results.json", results)
        if spec.evaluate == "sorting":
            write_sorting_table(results, out)
        if plots:
            plot_results(results, out)
    return results


_SORTING_COLUMNS = ("TP", "FP", "TN", "FN", "precision", "recall")


def sorting_table(results: dict) -> dict[str, dict[str, float]]:
    """Fig. 3 (right): per method (and ``expert``), the TP / FP / TN / FN counts summed over
    runs and the precision TP / (TP + FP) and recall TP / (TP + FN) of the pooled counts."""
    rows = {m: rec["sorting"] for m, rec in results["methods"].items() if "sorting" in rec}
    if "sorting" in results.get("expert", {}):
        rows["expert"] = results["expert"]["sorting"]
    table = {}
    for m, runs in rows.items():
        c = {k: int(sum(r[k] for r in runs)) for k in ("TP", "FP", "TN", "FN")}
        c["precision"] = c["TP"] / (c["TP"] + c["FP"]) if c["TP"] + c["FP"] else 0.0
        c["recall"] = c["TP"] / (c["TP"] + c["FN"]) if c["TP"] + c["FN"] else 0.0
        table[m] = c
    return table


def write_sorting_table(results: dict, out: str | os.PathLike) -> list[Path]:
    """Write :func:`sorting_table` to ``sorting.json`` and ``sorting.csv``."""
    out = Path(out)
    table = sorting_table(results)
    _write_json(out / "sorting.json", {"experiment": results["experiment"],
                                       "runs": results["config"]["runs"], "rows": table})
    lines = ["method," + ",".join(_SORTING_COLUMNS)]
    for m, row in table.items():
        lines.append(",".join([m] + [f"{row[k]:.4f}" if isinstance(row[k], float)
                                     else str(row[k]) for k in _SORTING_COLUMNS]))
    text = "\n".join(lines) + "\n"
    atomic_write(out / "sorting.csv", lambda fh: fh.write(text.encode()))
    return [out / "sorting.json", out / "sorting.csv"]


def _write_json(path: Path, obj) -> None:
    text = json.dumps(obj, indent=1)
    atomic_write(path, lambda fh: fh.write(text.encode()))


def _mean_band(rows: list[list[float]]) -> tuple[list[float], list[float]]:
    """Per-session mean and the half-width of a 95% normal-approximation band."""
    t = torch.tensor(rows, dtype=torch.float64)
    mean = t.mean(0)
    n = t.shape[0]
    half = (1.96 * t.std(0, unbiased=True) / math.sqrt(n)) if n > 1 else torch.zeros_like(mean)
    return mean.tolist(), half.tolist()


def summarize(results: dict) -> dict[str, dict[str, float]]:
    """Final-session mean of each metric per method, plus mean seconds per session."""
    table = {}
    for m, rec in results["methods"].items():
        row = {}
        for k in ("kl", "lba", "log_likelihood"):
            if rec.get(k) is None:
                row[k] = float("nan")
                continue
            mean, half = _mean_band(rec[k])
            row[k], row[f"{k}_ci"] = mean[-1], half[-1]
        secs = torch.tensor(rec["seconds"], dtype=torch.float64)
        row["seconds_per_session"] = float(secs.mean())
        row["seconds_per_run"] = float(secs.sum(-1).mean())
        table[m] = row
    return table


def format_summary(results: dict) -> str:
    """A plain-text table of :func:`summarize`."""
    table = summarize(results)
    cfg = results["config"]
    breach = any("breach_success_rate" in rec for rec in results["methods"].values())
    lines = [f"{results['experiment']}: {cfg['runs']} runs x {cfg['sessions']} sessions x "
             f"{cfg['trajectories']} trajectories of length {cfg['length']}",
             f"{'method':<14}{'final KL':>18}{'final LBA':>18}{'s/session':>12}{'s/run':>10}"
             + (f"{'breach':>18}" if breach else "")]
    for m, row in table.items():
        kl = ("-" if math.isnan(row["kl"]) else f"{row['kl']:.4f} ± {row['kl_ci']:.4f}")
        lba = f"{row['lba']:.4f} ± {row['lba_ci']:.4f}"
        line = (f"{m:<14}{kl:>18}{lba:>18}{row['seconds_per_session']:>12.4f}"
                f"{row['seconds_per_run']:>10.3f}")
        if breach:
            line += f"{_rate(results['methods'][m].get('breach_success_rate')):>18}"
        lines.append(line)
    if breach and "breach_success_rate" in results.get("expert", {}):
        lines.append(f"{'expert':<14}{'':>58}"
                     f"{_rate(results['expert']['breach_success_rate']):>18}")
    if any("sorting" in rec for rec in results["methods"].values()):
        lines.append("sorting (summed over runs):")
        lines.append(f"{'method':<14}" + "".join(f"{c:>10}" for c in _SORTING_COLUMNS))
        for m, row in sorting_table(results).items():
            lines.append(f"{m:<14}" + "".join(
                f"{row[c]:>10.3f}" if isinstance(row[c], float) else f"{row[c]:>10d}"
                for c in _SORTING_COLUMNS))
    return "\n".join(lines)


def _rate(rates: list[float] | None) -> str:
    """Mean breach success rate over runs with a 95% band (``-`` if absent)."""
    if not rates:
        return "-"
    mean, half = _mean_band([[r] for r in rates])
    return f"{mean[0]:.3f} ± {half[0]:.3f}"


def plot_results(results: dict, out: str | os.PathLike) -> list[Path]:
    """Write ``kl.png`` and ``lba.png``: per-session mean with a 95% band, one line per method."""
    # Draw on a Figure with its own Agg canvas: no pyplot, so the caller's backend (e.g. a
    # notebook's inline backend) is left alone.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    out = Path(out)
    written = []
    for metric, ylabel in (("kl", "KL(P || P*)"), ("lba", "LBA")):
        fig = Figure(figsize=(5.5, 3.6), dpi=120)
        FigureCanvasAgg(fig)
        ax = fig.subplots()
        drew = False
        for m, rec in results["methods"].items():
            if rec.get(metric) is None:
                continue
            mean, half = _mean_band(rec[metric])
            x = list(range(1, len(mean) + 1))
            lo = [a - b for a, b in zip(mean, half)]
            hi = [a + b for a, b in zip(mean, half)]
            ax.plot(x, mean, marker="o", ms=3, label=m)
            ax.fill_between(x, lo, hi, alpha=0.2)
            drew = True
        if metric == "kl" and drew:
            ax.set_yscale("log")  # RIFOM's KL is an order of magnitude above RIMEO's
        ax.xaxis.get_major_locator().set_params(integer=True)
        ax.set_xlabel("session")
        ax.set_ylabel(ylabel)
        ax.set_title(f"{results['experiment']}: {ylabel}")
        ax.grid(alpha=0.3)
        if drew:
            ax.legend()
        fig.tight_layout()
        path = out / f"{metric}.png"
        fig.savefig(path)
        written.append(path)
    return written

