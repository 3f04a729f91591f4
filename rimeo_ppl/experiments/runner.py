"""The unit of work: :func:`run_one` (one run of every method, a pure function of the
spec and the run index) and :func:`merge` (runs, in any order, into one experiment).

Each run draws its own data stream (seeded by the run index) and feeds the *same*
sessions to every method, so methods are compared on identical data.  Progress and
per-run diagnostics go to the ``rimeo_ppl.experiments`` logger.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..metrics import first_step_policy
from .plots import plot_dir
from .results import EXPERT, SESSION_METRICS, collect_results, write_files
from .spec import (
    EVALUATIONS,
    ExperimentError,
    ExperimentSpec,
    check_labelled,
    config_key,
    learner_kwargs,
    spec_from_config,
)
from .spec import load_domain as _load_domain

__all__ = ["ExperimentResult", "RunResult", "merge", "run_one", "write_results"]

log = logging.getLogger("rimeo_ppl.experiments")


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


def _evaluate(spec: ExperimentSpec, policy: torch.Tensor, run: int) -> dict:
    """Score a final policy with the domain's simulation (``spec.evaluate``)."""
    key = EVALUATIONS[spec.evaluate][1]
    hook = getattr(_problem_of(_load_domain(spec.domain)), "hook", None)
    fn = hook(f"evaluate:{spec.evaluate}") if hook is not None else None
    if fn is None:
        raise ExperimentError(f"domain {spec.domain_name!r} registers no evaluation "
                              f"{spec.evaluate!r} (hook 'evaluate:{spec.evaluate}')")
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
        raise ExperimentError(f"unknown data source {spec.data!r}")
    return stream, p_true


def _problem_of(dom):
    """The domain's :class:`~rimeo_ppl.problem.TabularProblem` (a domain module's
    ``problem()``), or ``dom`` itself."""
    return dom.problem() if callable(getattr(dom, "problem", None)) else dom


def _labelled_steps(spec: ExperimentSpec, dom, run: int) -> tuple[list, list]:
    """``spec.labelled`` labelled trajectories ``(noisy, truth)`` of the run: the domain's
    ``labelled(count, seed, data=spec.data, length=..., noise=...)`` (a recorded
    experiment's labels: the domain's labelled recording), else its ``simulate`` on a
    seed no run's data stream uses (``10_007 * s + 5_003`` never equals ``10_007 * s' + 17``)."""
    if callable(getattr(dom, "labelled", None)):
        length = spec.length if spec.data == "sim" else None
        return dom.labelled(spec.labelled, spec.seed + run, data=spec.data, length=length,
                            noise=spec.noise)
    gen = torch.Generator().manual_seed(10_007 * (spec.seed + run) + 5_003)
    noisy, truth = dom.simulate(spec.labelled, spec.length, spec.noise, gen)[:2]
    return noisy, truth


def _run_method(spec: ExperimentSpec, method: str, learner, stream: list, labelled,
                score) -> tuple[dict, dict, torch.Tensor]:
    """Feed one learner the run's sessions (labelled steps first): its per-session
    metrics, arrays and final policy (``score(result)``: the session's KL and LBA)."""
    if labelled is not None:
        learner.calibrate(*labelled)
    rec: dict[str, list] = {k: [] for k in SESSION_METRICS}
    thetas, rels = [], []
    for data in stream:
        res = learner.session(data)
        kl, lba = score(res)
        rec["kl"].append(kl)
        rec["lba"].append(lba)
        rec["seconds"].append(res.seconds)
        rec["log_likelihood"].append(res.log_likelihood)
        thetas.append(res.theta.detach().numpy())
        if res.reliability is not None:
            rels.append(res.reliability.detach().numpy())
        log.debug("%s %s session %d: lba %.4f kl %s (%.3f s)", spec.name, method,
                  res.session, rec["lba"][-1], rec["kl"][-1], res.seconds)
    arrays = {f"{method}.theta": np.stack(thetas)}
    if rels:
        arrays[f"{method}.reliability"] = np.stack(rels)
    final = first_step_policy(res.policy)
    arrays[f"{method}.policy"] = final.numpy()
    return rec, arrays, final


def run_one(spec: ExperimentSpec, run: int) -> RunResult:
    """One run: draw the data stream, feed every method, score each session."""
    from ..learners import make_learner, warm_up
    from ..metrics import kl_reliability, learned_behavior_accuracy

    t0 = time.perf_counter()
    if spec.evaluate is not None and spec.evaluate not in EVALUATIONS:
        raise ExperimentError(f"unknown evaluation {spec.evaluate!r}")
    check_labelled(spec)
    warm_up()  # one-time costs paid before sessions are timed
    dom = _load_domain(spec.domain)
    mdp = dom.mdp()
    expert = first_step_policy(dom.expert_policy())
    # A converted problem (interop.TabularProblem) scores LBA without its absorbing states.
    scorer = dom if hasattr(dom, "absorbing_states") else mdp
    stream, p_true = _data_stream(spec, dom, run)
    labelled = _labelled_steps(spec, dom, run) if spec.labelled else None

    def score(res) -> tuple:
        kl = None if res.reliability is None else kl_reliability(p_true, res.reliability)
        return kl, float(learned_behavior_accuracy(res.policy, expert, scorer))

    metrics: dict[str, dict[str, list]] = {}
    arrays: dict[str, np.ndarray] = {"true_reliability": p_true.numpy()}
    evaluations: dict[str, dict] = {}
    for method in spec.methods:
        learner = make_learner(method, mdp, seed=spec.seed + run,
                               **learner_kwargs(spec, method, p_true))
        metrics[method], mine, final = _run_method(spec, method, learner, stream, labelled,
                                                   score)
        arrays.update(mine)
        if spec.evaluate is not None:
            evaluations[method] = _evaluate(spec, final, run)
        rec = metrics[method]
        log.info("%s run %d %s: final lba %.4f kl %s, %.2f s", spec.name, run, method,
                 rec["lba"][-1], "-" if rec["kl"][-1] is None else f"{rec['kl'][-1]:.4g}",
                 sum(rec["seconds"]))
    if spec.evaluate is not None:
        evaluations[EXPERT] = _evaluate(spec, expert, run)
    return RunResult(run, metrics, arrays, evaluations, time.perf_counter() - t0,
                     spec.config())


@dataclass
class ExperimentResult:
    """The runs of one experiment, merged (:func:`merge`), in run order."""

    spec: ExperimentSpec
    runs: list[RunResult]
    wall_seconds: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """The nested results dict (``results.json``; :func:`.results.collect_results`)."""
        return collect_results(self.spec, self.runs, self.wall_seconds)

    def write(self, out: str | os.PathLike, *, plots: bool = True) -> list[Path]:
        """Write the experiment's files and figures (:func:`write_results`)."""
        return write_results(self.spec, self.runs, out, results=self.to_dict(), plots=plots)


def write_results(spec: ExperimentSpec, per_run, out: str | os.PathLike, *,
                  results: dict | None = None, plots: bool = True) -> list[Path]:
    """Write ``results.csv``, ``runs.npz``, ``results.json`` (and ``sorting.*`` and the
    figures) for the runs; each file atomically.  Returns the paths written."""
    results = collect_results(spec, per_run) if results is None else results
    written = write_files(spec, per_run, out, results)
    if plots:
        written += plot_dir(out)
    log.info("%s: wrote %s", spec.name, ", ".join(p.name for p in written))
    return written


def merge(results, spec: ExperimentSpec | None = None, *,
          wall_seconds: float | None = None) -> ExperimentResult:
    """Merge :func:`run_one` results, given in any order, into one experiment.

    Checks that every result comes from the same configuration (that of ``spec``; by
    default the one recorded in the results) and that the runs are exactly
    ``0 .. spec.runs - 1``, once each; raises ``ValueError`` naming what differs."""
    per_run = sorted(results, key=lambda r: r.run)
    if spec is None:
        if not per_run or per_run[0].config is None:
            raise ExperimentError("merge: pass spec= (the results carry no configuration)")
        spec = spec_from_config({**per_run[0].config, "runs": len(per_run)})
    key = config_key(spec.config())
    other = [r.run for r in per_run if r.config is not None and config_key(r.config) != key]
    if other:
        raise ExperimentError(f"merge: run(s) {other} come from another configuration than "
                         f"{spec.name!r}")
    got = [r.run for r in per_run]
    if got != list(range(spec.runs)):
        dup = sorted({r for r in got if got.count(r) > 1})
        missing = sorted(set(range(spec.runs)) - set(got))
        extra = sorted(set(got) - set(range(spec.runs)))
        raise ExperimentError(f"merge: {spec.name} has runs 0..{spec.runs - 1}; "
                         + "; ".join(f"{what} {v}" for what, v in (
                             ("missing", missing), ("duplicated", dup), ("unknown", extra))
                             if v))
    return ExperimentResult(spec, per_run, wall_seconds)
