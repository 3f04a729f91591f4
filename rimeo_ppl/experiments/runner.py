"""Experiment runner: many independent runs of several methods, in parallel, to files + figures.

An experiment is a :class:`ExperimentSpec`: a domain (MDP, expert, true reliabilities and
a data source) plus session sizes.  Each *run* draws its own data stream (seeded by the
run index) and feeds the *same* sessions to every method, so methods are compared on
identical data.  :func:`run_one` is the unit of work (one run, every method: a pure
function of the spec and the run index); :func:`merge` merges its results, in any order,
into an :class:`ExperimentResult`; :func:`run_experiment` maps it over the runs on an
executor (:mod:`.executors`: this process, worker processes, Ray tasks), keeping each
run's shard in ``out/runs/`` as it finishes and resuming from them (:mod:`.schedule`),
and :func:`write_results` writes the merged files.

Output (``out/``):

* ``results.csv``: the tidy long table, one row per value, columns ``experiment, method,
  run, session, metric, value`` (``session`` empty for the evaluations of the final
  policy; ``method`` ``expert`` for the expert's);
* ``runs.npz``: per method ``M`` the learned ``M.theta`` ``[runs, sessions, K]``,
  ``M.reliability`` ``[runs, sessions, M]`` (absent for methods without an observation
  model) and the final policy ``M.policy`` ``[runs, S, A]``; ``true_reliability``
  ``[runs, M]`` (the reference ``P(psi)`` of each run), ``expert_policy``, ``true_theta``
  (if the domain has one), the feature / state / action names and ``config`` (JSON);
* ``results.json``: ``{"experiment", "config", "methods": {METHOD: {"kl", "lba",
  "seconds", "log_likelihood"}}}`` (lists over runs of lists over sessions; ``kl`` is
  ``null`` for methods without an observation model), the evaluations, ``wall_seconds``;
* the figures of :mod:`.plots` (``rimeo plot out/`` redraws them from the two files above);
* ``runs/run-NNNNN.npz``: one shard per run (:mod:`.schedule`).

Evaluations of the final policy (``ExperimentSpec.evaluate``), after the last session of
each run: ``"sorting"`` runs the domain's ``evaluate_sorting`` on every method's final
policy and on the expert's (``methods[M]["sorting"]`` and ``expert["sorting"]``: a list
over runs of ``SortingResult.to_dict()``; the pooled table goes to ``sorting.json``,
``{"experiment", "runs", "rows": {M: {"TP", "FP", "TN", "FN", "precision", "recall"}}}``,
and ``sorting.csv``); ``"breach"`` runs ``evaluate_breach`` (``methods[M]
["breach_success_rate"]``, ``expert["breach_success_rate"]``: lists over runs, and the
full results under ``"breach"``).  ``evaluate_options`` are passed on (e.g.
``{"collections": 1}``), plus ``seed = spec.seed + run``.

Process hygiene: the caller's process is left alone (no thread count, no global random
state); worker processes (``jobs > 1``, Ray tasks) run single-threaded.  Progress and per-run
diagnostics go to the ``rimeo_ppl.experiments`` logger.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..data import atomic_write

__all__ = [
    "EVALUATIONS",
    "ExperimentResult",
    "ExperimentSpec",
    "RunResult",
    "collect_results",
    "config_key",
    "format_summary",
    "mean_ci",
    "merge",
    "run_experiment",
    "run_one",
    "sorting_table",
    "spec_from_config",
    "summarize",
    "tidy_rows",
    "write_results",
    "write_sorting_table",
]

log = logging.getLogger("rimeo_ppl.experiments")

#: Per-session metrics of every method (``kl`` only for methods with an observation model).
SESSION_METRICS = ("kl", "lba", "seconds", "log_likelihood")
#: Methods given the true ``P(psi)`` (option ``reliability``) in every run.
ORACLES = ("robust-oracle", "rimeo-ml-oracle")
CSV_COLUMNS = ("experiment", "method", "run", "session", "metric", "value")


@dataclass
class ExperimentSpec:
    """What an experiment runs.

    Attributes:
        name: the experiment key (``onion-sim``, ``patrol-sim``, ...).
        domain: importable module path of the domain (``rimeo_ppl.domains.onion_sorting``),
            or an object with the same interface (``mdp()``, ``expert_policy()``,
            ``true_reliability(noise)``, ``simulate(...)``), e.g. a
            :class:`rimeo_ppl.interop.TabularProblem`.
        methods: method keys (see :func:`rimeo_ppl.learners.make_learner`).
        runs, sessions, trajectories, length: sizes (trajectories per session, steps each).
        noise: the synthetic perception noise passed to the domain's ``simulate``.
        seed: base seed; run ``r`` uses ``seed + r``.
        data: ``"sim"`` (the domain's synthetic noise) or ``"recorded"`` (a domain's
            ``recorded_sessions`` hook, e.g. PyBullet demonstrations; the reference
            ``P(psi)`` for KL and the robust oracle is then the domain's
            ``recorded_reliability`` if it has one, else ``true_reliability(noise)``).
        learner_options: keyword arguments for every learner.
        method_options: ``{method: {option: value}}``, keyword arguments for one method's
            learner (over ``learner_options``).
        evaluate: ``None``, ``"sorting"`` or ``"breach"``: evaluate each method's final
            policy (and the expert's) in the domain's simulation (module docstring).
        evaluate_options: keyword arguments for the evaluation function.
    """

    name: str
    domain: Any
    methods: Sequence[str]
    runs: int
    sessions: int
    trajectories: int
    length: int
    noise: float = 0.3
    seed: int = 0
    data: str = "sim"
    learner_options: dict = field(default_factory=dict)
    method_options: dict = field(default_factory=dict)
    evaluate: str | None = None
    evaluate_options: dict = field(default_factory=dict)

    @property
    def domain_name(self) -> str:
        """The domain's module path, or the ``name`` of a domain object."""
        if isinstance(self.domain, str):
            return self.domain
        return str(getattr(self.domain, "name", type(self.domain).__name__))

    def config(self) -> dict:
        """The spec as plain JSON data (a domain object by its name)."""
        cfg = {f.name: getattr(self, f.name) for f in fields(self)}
        cfg["domain"] = self.domain_name
        cfg["methods"] = list(self.methods)
        cfg["learner_options"] = _jsonable(self.learner_options)
        cfg["method_options"] = {m: _jsonable(o) for m, o in self.method_options.items()}
        cfg["evaluate_options"] = _jsonable(self.evaluate_options)
        return cfg


def _jsonable(d: dict) -> dict:
    out = {}
    for k, v in d.items():
        if torch.is_tensor(v):
            v = v.tolist()
        elif isinstance(v, np.ndarray):
            v = v.tolist()
        out[k] = v
    return out


#: ``ExperimentSpec.evaluate`` -> (function in the domain's ``sim`` module, result key).
EVALUATIONS = {"sorting": ("evaluate_sorting", "sorting"),
               "breach": ("evaluate_breach", "breach")}
_EXPERT = "_expert"
_EXTRA_KEYS = ("sorting", "breach", "breach_success_rate")


def _load_domain(domain):
    if isinstance(domain, str):
        import importlib

        return importlib.import_module(domain)
    return domain


def _evaluate(spec: ExperimentSpec, policy: torch.Tensor, run: int) -> dict:
    """Score a final policy with the domain's simulation (``spec.evaluate``)."""
    import importlib

    fn_name, key = EVALUATIONS[spec.evaluate]
    fn = getattr(importlib.import_module(f"{spec.domain_name}.sim"), fn_name)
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


def _first_step(policy: torch.Tensor) -> torch.Tensor:
    """A finite-horizon policy's first step ``[S, A]`` (the learners report that one)."""
    return policy[0] if policy.dim() == 3 else policy


@dataclass
class RunResult:
    """What one run returns (:func:`run_one`).

    Attributes:
        run: the run index.
        metrics: ``{method: {metric: [value per session]}}`` (``kl`` values ``None`` for
            methods without an observation model).
        arrays: ``{"M.theta": [sessions, K], "M.reliability": [sessions, M],
            "M.policy": [S, A], "true_reliability": [M]}`` (numpy).
        evaluations: ``{method or "_expert": {key: value}}`` for ``spec.evaluate``.
        seconds: wall time of the run.
        config: the spec's :meth:`ExperimentSpec.config` (what :func:`merge` checks).
    """

    run: int
    metrics: dict[str, dict[str, list]]
    arrays: dict[str, np.ndarray]
    evaluations: dict[str, dict] = field(default_factory=dict)
    seconds: float = 0.0
    config: dict | None = None


def _data_stream(spec: ExperimentSpec, dom, run: int, ground_truth: bool = False
                 ) -> tuple[list, torch.Tensor]:
    """The run's sessions and its reference ``P(psi)``; with ``ground_truth``, the
    simulated sessions' true pairs instead of their observations (the noise-free
    ceiling of ``benchmarks/noise_sweep.py``)."""
    p_true = dom.true_reliability(spec.noise)
    if spec.data == "sim":
        gen = torch.Generator().manual_seed(10_007 * (spec.seed + run) + 17)
        stream = [dom.simulate(spec.trajectories, spec.length, spec.noise, gen)[int(ground_truth)]
                  for _ in range(spec.sessions)]
    elif spec.data == "recorded" and not ground_truth:
        stream = dom.recorded_sessions(spec.sessions, spec.trajectories, spec.length,
                                       seed=spec.seed + run)
        if hasattr(dom, "recorded_reliability"):  # the recording's own reference P(psi)
            p_true = dom.recorded_reliability(spec.sessions, spec.trajectories, spec.length,
                                              seed=spec.seed + run)
    else:
        raise ValueError(f"unknown data source {spec.data!r}")
    return stream, p_true


def run_one(spec: ExperimentSpec, run: int) -> RunResult:
    """One run: draw the data stream, feed every method, score each session."""
    from ..learners import make_learner
    from ..metrics import kl_reliability, learned_behavior_accuracy

    t0 = time.perf_counter()
    if spec.evaluate is not None and spec.evaluate not in EVALUATIONS:
        raise ValueError(f"unknown evaluation {spec.evaluate!r}")
    _warm_up()
    dom = _load_domain(spec.domain)
    mdp = dom.mdp()
    expert = _first_step(dom.expert_policy())
    # A converted problem (interop.TabularProblem) scores LBA without its absorbing states.
    scorer = dom if hasattr(dom, "absorbing_states") else mdp
    stream, p_true = _data_stream(spec, dom, run)
    metrics: dict[str, dict[str, list]] = {}
    arrays: dict[str, np.ndarray] = {"true_reliability": p_true.numpy()}
    evaluations: dict[str, dict] = {}
    for method in spec.methods:
        # Every learner plans over the experiment's trajectory length: recorded data (patrol's
        # in-view segments) can be shorter in some sessions than in later ones, so the
        # horizon is not left to the first session to fix.
        options = {"horizon": spec.length, **spec.learner_options,
                   **spec.method_options.get(method, {})}
        if method in ORACLES:  # the oracle learners are given the true P(psi)
            options["reliability"] = p_true
        learner = make_learner(method, mdp, seed=spec.seed + run, **options)
        rec: dict[str, list] = {k: [] for k in SESSION_METRICS}
        thetas, rels = [], []
        for data in stream:
            res = learner.session(data)
            rel = res.reliability
            rec["kl"].append(None if rel is None else kl_reliability(p_true, rel))
            rec["lba"].append(float(learned_behavior_accuracy(res.policy, expert, scorer)))
            rec["seconds"].append(res.seconds)
            rec["log_likelihood"].append(res.log_likelihood)
            thetas.append(res.theta.detach().numpy())
            if rel is not None:
                rels.append(rel.detach().numpy())
            log.debug("%s run %d %s session %d: lba %.4f kl %s (%.3f s)", spec.name, run,
                      method, res.session, rec["lba"][-1], rec["kl"][-1], res.seconds)
        final = _first_step(res.policy).detach()
        arrays[f"{method}.theta"] = np.stack(thetas)
        if rels:
            arrays[f"{method}.reliability"] = np.stack(rels)
        arrays[f"{method}.policy"] = final.numpy()
        if spec.evaluate is not None:
            evaluations[method] = _evaluate(spec, final, run)
        metrics[method] = rec
        log.info("%s run %d %s: final lba %.4f kl %s, %.2f s", spec.name, run, method,
                 rec["lba"][-1], _fmt_opt(rec["kl"][-1]), sum(rec["seconds"]))
    if spec.evaluate is not None:
        evaluations[_EXPERT] = _evaluate(spec, expert, run)
    return RunResult(run, metrics, arrays, evaluations, time.perf_counter() - t0,
                     spec.config())


def _fmt_opt(x) -> str:
    return "-" if x is None else f"{x:.4g}"


def _warm_up() -> None:
    """Pay one-time costs before timing sessions (:func:`rimeo_ppl.learners.warm_up`)."""
    from ..learners import warm_up

    warm_up()


def run_experiment(spec: ExperimentSpec, out: str | os.PathLike | None = None, *,
                   jobs: int | None = None, progress: bool = True, plots: bool = True,
                   executor: str | Any = "local", address: str | None = None,
                   retries: int = 1, fresh: bool = False) -> dict[str, Any]:
    """Run ``spec`` and, with ``out``, write its files and figures; returns the results
    dict (``results.json``).

    With ``out``, the folder is created and checked for writability before any run
    starts; each run's shard is written to ``out/runs/`` as soon as it finishes, and a
    rerun skips the runs whose shards are there (``fresh=True`` discards them), so an
    interrupted experiment resumes where it stopped (:mod:`.schedule`).

    Args:
        jobs: worker processes for ``executor="local"`` (default 1: in this process), or
            the cap on tasks in flight for ``"ray"``.
        executor: ``"local"``, ``"ray"`` or an :class:`.executors.Executor`.
        address: the Ray cluster (``"auto"``, ``"HOST:PORT"``; default: a local instance).
        retries: times a failed run is tried again before it is reported (the other runs
            go on; :class:`.schedule.RunsFailedError` at the end).
    """
    from .schedule import Cell, execute

    t0 = time.perf_counter()
    log.info("%s: %d runs x %d sessions x %d trajectories of length %d, methods %s",
             spec.name, spec.runs, spec.sessions, spec.trajectories, spec.length,
             ",".join(spec.methods))
    per_run = execute([Cell(spec, None if out is None else Path(out))], executor, jobs=jobs,
                      address=address, retries=retries, progress=progress, fresh=fresh)[0]
    merged = merge(per_run, spec, wall_seconds=time.perf_counter() - t0)
    results = merged.to_dict()
    if out is not None:
        write_results(spec, merged.runs, out, results=results, plots=plots)
    return results


@dataclass
class ExperimentResult:
    """The runs of one experiment, merged (:func:`merge`), in run order."""

    spec: ExperimentSpec
    runs: list[RunResult]
    wall_seconds: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """The nested results dict (``results.json``; :func:`collect_results`)."""
        return collect_results(self.spec, self.runs, self.wall_seconds)

    def tidy_rows(self) -> list[tuple]:
        """The rows of ``results.csv`` (:func:`tidy_rows`)."""
        return tidy_rows(self.to_dict())

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays of ``runs.npz`` (:func:`run_arrays`)."""
        return run_arrays(self.spec, self.runs)

    def write(self, out: str | os.PathLike, *, plots: bool = True) -> list[Path]:
        """Write the experiment's files and figures (:func:`write_results`)."""
        return write_results(self.spec, self.runs, out, results=self.to_dict(), plots=plots)


def config_key(config: dict) -> str:
    """What a run's result depends on: a digest of the spec's config without ``runs``
    (run ``r`` of a 10-run and of a 50-run experiment are the same run)."""
    import hashlib

    rest = {k: v for k, v in config.items() if k != "runs"}
    text = json.dumps(rest, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def spec_from_config(config: dict) -> ExperimentSpec:
    """The spec of a config (:meth:`ExperimentSpec.config`); its domain must be an
    importable module path (a domain object is saved by its name only)."""
    names = {f.name for f in fields(ExperimentSpec)}
    spec = ExperimentSpec(**{k: v for k, v in config.items() if k in names})
    spec.methods = tuple(spec.methods)
    try:
        _load_domain(spec.domain)
    except ImportError as exc:
        raise ValueError(f"the runs' domain {spec.domain!r} is not an importable module "
                         f"(a domain object): pass spec=") from exc
    return spec


def merge(results, spec: ExperimentSpec | None = None, *,
          wall_seconds: float | None = None) -> ExperimentResult:
    """Merge :func:`run_one` results, given in any order, into one experiment.

    Checks that every result comes from the same configuration (that of ``spec``; by
    default the one recorded in the results) and that the runs are exactly
    ``0 .. spec.runs - 1``, once each; raises ``ValueError`` naming what differs."""
    per_run = sorted(results, key=lambda r: r.run)
    if spec is None:
        if not per_run or per_run[0].config is None:
            raise ValueError("merge: pass spec= (the results carry no configuration)")
        spec = spec_from_config({**per_run[0].config, "runs": len(per_run)})
    key = config_key(spec.config())
    other = [r.run for r in per_run if r.config is not None and config_key(r.config) != key]
    if other:
        raise ValueError(f"merge: run(s) {other} come from another configuration than "
                         f"{spec.name!r}")
    got = [r.run for r in per_run]
    if got != list(range(spec.runs)):
        dup = sorted({r for r in got if got.count(r) > 1})
        missing = sorted(set(range(spec.runs)) - set(got))
        extra = sorted(set(got) - set(range(spec.runs)))
        raise ValueError(f"merge: {spec.name} has runs 0..{spec.runs - 1}; "
                         + "; ".join(f"{what} {v}" for what, v in (
                             ("missing", missing), ("duplicated", dup), ("unknown", extra))
                             if v))
    return ExperimentResult(spec, per_run, wall_seconds)


def collect_results(spec: ExperimentSpec, per_run: Sequence[RunResult],
                    wall_seconds: float | None = None) -> dict[str, Any]:
    """The nested results dict (``results.json``) of the runs, in run order."""
    per_run = sorted(per_run, key=lambda r: r.run)
    methods = {m: {k: [r.metrics[m][k] for r in per_run] for k in SESSION_METRICS}
               for m in spec.methods}
    for m in methods.values():
        if all(v is None for run in m["kl"] for v in run):
            m["kl"] = None
    for m in spec.methods:
        for k in _EXTRA_KEYS:
            if per_run and k in per_run[0].evaluations.get(m, {}):
                methods[m][k] = [r.evaluations[m][k] for r in per_run]
    results = {"experiment": spec.name, "config": spec.config(), "methods": methods,
               "wall_seconds": wall_seconds}
    if spec.evaluate is not None and per_run:
        results["expert"] = {k: [r.evaluations[_EXPERT][k] for r in per_run]
                             for k in _EXTRA_KEYS if k in per_run[0].evaluations[_EXPERT]}
    return results


# ---------------------------------------------------------------------- files
def tidy_rows(results: dict) -> list[tuple]:
    """The long table of a results dict: ``(experiment, method, run, session, metric,
    value)`` rows; ``session`` is ``None`` for evaluations of the final policy."""
    name = results["experiment"]
    rows: list[tuple] = []
    for m, rec in results["methods"].items():
        for metric in SESSION_METRICS:
            runs = rec.get(metric)
            if runs is None:
                continue
            for r, per_session in enumerate(runs):
                for s, v in enumerate(per_session, start=1):
                    if v is not None:
                        rows.append((name, m, r, s, metric, float(v)))
    evaluated = {m: rec for m, rec in results["methods"].items()}
    if "expert" in results:
        evaluated["expert"] = results["expert"]
    for m, rec in evaluated.items():
        for r, d in enumerate(rec.get("sorting", [])):
            for k, v in d.items():
                rows.append((name, m, r, None, f"sorting_{k}", float(v)))
        for r, v in enumerate(rec.get("breach_success_rate", [])):
            if v is not None:
                rows.append((name, m, r, None, "breach_success_rate", float(v)))
    return rows


def _csv_text(rows: Sequence[tuple]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for e, m, r, s, metric, v in rows:
        w.writerow([e, m, r, "" if s is None else s, metric, repr(float(v))])
    return buf.getvalue()


def _names(mdp) -> dict[str, np.ndarray]:
    return {"obs_feature_names": np.array(mdp.obs_feature_names, dtype=str),
            "reward_feature_names": np.array(mdp.reward_feature_names, dtype=str),
            "state_names": np.array(mdp.state_names, dtype=str),
            "action_names": np.array(mdp.action_names, dtype=str)}


def run_arrays(spec: ExperimentSpec, per_run: Sequence[RunResult]) -> dict[str, np.ndarray]:
    """The ``runs.npz`` arrays: per-run arrays stacked over runs, plus the domain's."""
    per_run = sorted(per_run, key=lambda r: r.run)
    keys = sorted({k for r in per_run for k in r.arrays})
    out = {k: np.stack([r.arrays[k] for r in per_run]) for k in keys
           if all(k in r.arrays for r in per_run)}
    dom = _load_domain(spec.domain)
    mdp = dom.mdp()
    out["expert_policy"] = _first_step(dom.expert_policy()).numpy()
    theta = getattr(dom, "true_theta", None)
    theta = theta() if callable(theta) else None
    if theta is not None:
        out["true_theta"] = np.asarray(theta, dtype=np.float64)
    out.update(_names(mdp))
    out["runs"] = np.array([r.run for r in per_run], dtype=np.int64)
    out["config"] = np.array(json.dumps(spec.config()))
    return out


def write_results(spec: ExperimentSpec, per_run: Sequence[RunResult],
                  out: str | os.PathLike, *, results: dict | None = None,
                  plots: bool = True) -> list[Path]:
    """Write ``results.csv``, ``runs.npz``, ``results.json`` (and ``sorting.*`` and the
    figures) for the runs; each file atomically.  Returns the paths written."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results = collect_results(spec, per_run) if results is None else results
    written = [out / "results.csv", out / "runs.npz", out / "results.json"]
    text = _csv_text(tidy_rows(results))
    atomic_write(written[0], lambda fh: fh.write(text.encode()))
    arrays = run_arrays(spec, per_run)
    atomic_write(written[1], lambda fh: np.savez(fh, **arrays))
    _write_json(written[2], results)
    if spec.evaluate == "sorting":
        written += write_sorting_table(results, out)
    if plots:
        from .plots import plot_dir

        written += plot_dir(out)
    log.info("%s: wrote %s", spec.name, ", ".join(p.name for p in written))
    return written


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


# ---------------------------------------------------------------------- summaries
def mean_ci(values, axis: int = 0, level: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """Mean over ``axis`` and the half-width of its Student-t confidence interval
    (``level``; 0 for a single run)."""
    from scipy.stats import t as student_t

    x = np.asarray(values, dtype=np.float64)
    mean = x.mean(axis)
    n = x.shape[axis]
    if n < 2:
        return mean, np.zeros_like(mean)
    sem = x.std(axis, ddof=1) / math.sqrt(n)
    return mean, student_t.ppf(0.5 + level / 2, n - 1) * sem


def _mean_band(rows: list[list[float]]) -> tuple[list[float], list[float]]:
    """Per-session mean and the half-width of its 95% confidence interval over runs."""
    mean, half = mean_ci(rows)
    return mean.tolist(), half.tolist()


def summarize(results: dict) -> dict[str, dict[str, float]]:
    """Final-session mean of each metric per method (with its 95% CI half-width), plus mean
    seconds per session and per run."""
    table = {}
    for m, rec in results["methods"].items():
        row = {}
        for k in ("kl", "lba", "log_likelihood"):
            if rec.get(k) is None:
                row[k] = float("nan")
                continue
            mean, half = _mean_band(rec[k])
            row[k], row[f"{k}_ci"] = mean[-1], half[-1]
        secs = np.asarray(rec["seconds"], dtype=np.float64)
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
             f"{cfg['trajectories']} trajectories of length {cfg['length']} "
             f"(mean ± 95% CI over runs)",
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
