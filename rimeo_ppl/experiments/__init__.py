"""Named experiments (the paper's figures), the runner, sweeps, plots and the demo."""

from __future__ import annotations

from dataclasses import replace

from .problems import load_problem, problem_experiment
from .runner import (
    ExperimentResult,
    ExperimentSpec,
    RunResult,
    format_summary,
    merge,
    run_experiment,
    run_one,
    summarize,
    write_results,
)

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


def run_sweep(base, grid, out, **kwargs):
    """Run a grid of experiments (:func:`.sweep.run_sweep`)."""
    from .sweep import run_sweep as _run_sweep

    return _run_sweep(base, grid, out, **kwargs)


def plot_dir(results_dir, dest=None):
    """Redraw every figure of a results folder (:func:`.plots.plot_dir`)."""
    from .plots import plot_dir as _plot_dir

    return _plot_dir(results_dir, dest)

#: The paper's settings.  onion-sim is Fig. 3 (left): 50 runs, 20 sessions of 2
#: trajectories of length 3, noise 0.3 on BlemishedOnion, OnionToBin, OnionToTable.
#: patrol-sim is Fig. 4 (middle): noise 0.3 on MoveForward and TurnRight.
EXPERIMENTS: dict[str, ExperimentSpec] = {
    "onion-sim": ExperimentSpec(
        name="onion-sim", domain="rimeo_ppl.domains.onion_sorting",
        methods=("rimeo", "rifom", "rimeo-bayes", "rimeo-ml", "mlirl"),
        runs=50, sessions=20, trajectories=2, length=3, noise=0.3),
    "patrol-sim": ExperimentSpec(
        name="patrol-sim", domain="rimeo_ppl.domains.perimeter_patrol",
        methods=("rimeo", "rifom", "rimeo-bayes", "rimeo-ml", "mlirl"),
        runs=50, sessions=20, trajectories=2, length=5, noise=0.3),
    # Recorded PyBullet demonstrations (rimeo_ppl.domains.*.recorded; cached on disk; each run
    # records its own data under seed + run, hence fewer default runs).  ``noise`` only sets the
    # reference P(psi) for the KL column (the perception's true P(psi) is unknown).
    # onion-pybullet is Fig. 3 (middle): LBA per session on recorded demonstrations.
    "onion-pybullet": ExperimentSpec(
        name="onion-pybullet", domain="rimeo_ppl.domains.onion_sorting",
        methods=("rimeo", "rifom", "rimeo-ml", "mlirl", "airl", "i2rl"),
        runs=10, sessions=20, trajectories=2, length=3, data="recorded"),
    # patrol-pybullet is Fig. 4 (right): LBA per session on recorded in-view segments
    # (sessions of 2 segments of at most 5 steps), plus the breach success rate of each
    # method's final policy (evaluate_breach, 20 trials).
    "patrol-pybullet": ExperimentSpec(
        name="patrol-pybullet", domain="rimeo_ppl.domains.perimeter_patrol",
        methods=("rimeo", "rifom", "rimeo-ml", "mlirl", "airl", "i2rl"),
        runs=10, sessions=20, trajectories=2, length=5, data="recorded", evaluate="breach"),
    # onion-sorting is Fig. 3 (right): sort 6 collections of 4 onions (2 blemished) with
    # the final policy of each method and the expert's; sorting.json / sorting.csv.
    "onion-sorting": ExperimentSpec(
        name="onion-sorting", domain="rimeo_ppl.domains.onion_sorting",
        methods=("rimeo", "rifom", "rimeo-ml", "mlirl", "airl"),
        runs=5, sessions=20, trajectories=2, length=3, data="recorded", evaluate="sorting"),
}


def experiment(name: str, **overrides) -> ExperimentSpec:
    """The named experiment's spec, with any field overridden (``None`` keeps the default)."""
    if name not in EXPERIMENTS:
        raise KeyError(f"unknown experiment {name!r}; choose from {sorted(EXPERIMENTS)}")
    return replace(EXPERIMENTS[name], **{k: v for k, v in overrides.items() if v is not None})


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
