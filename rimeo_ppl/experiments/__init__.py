"""Named experiments (the paper's figures), the runner, plots and the demo."""

from __future__ import annotations

from dataclasses import replace

from .runner import ExperimentSpec, format_summary, plot_results, run_experiment, summarize

__all__ = [
    "EXPERIMENTS",
    "ExperimentSpec",
    "experiment",
    "format_summary",
    "plot_results",
    "run_demo",
    "run_experiment",
    "summarize",
]

#: The paper's settings.  onion-sim is Fig. 3 (left): 50 runs, 20 sessions of 2
#: trajectories of length 3, noise 0.3 on BlemishedOnion, OnionToBin, OnionToTable.
#: patrol-sim is Fig. 4 (middle): noise 0.3 on MoveForward and TurnRight.
EXPERIMENTS: dict[str, ExperimentSpec] = {
    "onion-sim": ExperimentSpec(
        name="onion-sim", domain="domains.onion_sorting",
        methods=("rimeo", "rifom", "rimeo-bayes"),
        runs=50, sessions=20, trajectories=2, length=3, noise=0.3),
    "patrol-sim": ExperimentSpec(
        name="patrol-sim", domain="domains.perimeter_patrol",
        methods=("rimeo", "rifom", "rimeo-bayes"),
        runs=50, sessions=20, trajectories=2, length=5, noise=0.3),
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
    print(f"figures: {out}/kl.png, {out}/lba.png; table: {out}/results.json")
    return 0
