"""Named experiments (the paper's figures), the runner, sweeps, plots and the demo, in
four rooms (``docs/experiments.md``): the spec and registry (:mod:`.spec`, :mod:`.grid`,
:mod:`.problems`), results I/O and figures (:mod:`.results`, :mod:`.summary`,
:mod:`.plots`, :mod:`.report`), the unit of work (:mod:`.runner`) and orchestration
(:mod:`.executors`, :mod:`.schedule`, :mod:`.sweep`)."""

from __future__ import annotations

from .plots import plot_dir
from .problems import load_problem, problem_experiment
from .runner import ExperimentResult, RunResult, merge, run_one, write_results
from .schedule import run_experiment
from .spec import EXPERIMENTS as _NAMED
from .spec import ExperimentSpec, experiment
from .summary import format_summary, summarize
from .sweep import run_sweep

__all__ = [
    "EXPERIMENTS",
    "ExperimentResult",
    "ExperimentSpec",
    "RunResult",
    "experiment",
    "format_summary",
    "load_problem",
    "merge",
    "plot_dir",
    "problem_experiment",
    "run_demo",
    "run_experiment",
    "run_one",
    "run_sweep",
    "summarize",
    "write_results",
]

#: The named experiments, ``{name: ExperimentSpec}``: the paper's settings (the figure of
#: each is noted in :mod:`rimeo_ppl.experiments.spec`).
EXPERIMENTS = _NAMED


def run_demo(out: str = "runs/demo", jobs: int = 2) -> int:
    """``make demo``: onion-sim at a size that finishes in about a minute."""
    spec = experiment("onion-sim", runs=25)
    print(f"rimeo_ppl demo: {spec.name} (paper Fig. 3 left) with {spec.runs} runs; "
          f"full size: `rimeo experiment onion-sim`")
    results = run_experiment(spec, out, jobs=jobs)
    print(format_summary(results))
    print(f"figures: {out}/lba.png, {out}/kl.png, {out}/reliability.png; tables: "
          f"{out}/results.csv (tidy), {out}/runs.npz (theta, P*, policies)")
    return 0
