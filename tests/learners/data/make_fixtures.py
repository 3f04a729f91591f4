"""Writes the saved-learner fixtures of ``tests/learners/test_state.py`` (run once, with
the code of main 64cfcdf, format version 2; kept to show how the files were made).

For each learner kind: two sessions on a tiny MDP, saved (``<kind>.npz``), then a third
session whose resulting state and theta are the reference (``<kind>.next.npz``).
Usage: ``python tests/learners/data/make_fixtures.py tests/learners/data``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from rimeo_ppl import TabularMDP
from rimeo_ppl.data import NoisyTrajectory, save_trajectories
from rimeo_ppl.learners import make_learner

#: kind -> (method, options)
KINDS = {
    "rimeo": ("rimeo", {}),
    "rifom": ("rifom", {}),
    "rimeo-bayes": ("rimeo-bayes", {}),
    "mlirl": ("mlirl", {}),
    "airl": ("airl", {"rounds": 2}),
    "i2rl": ("i2rl", {}),
    "robust-oracle": ("robust-oracle", {"reliability": [0.8, 0.7, 0.9]}),
    "rimeo-ml": ("rimeo-ml", {}),
    "rimeo-ml-maxent": ("rimeo-ml", {"obs_step": "maxent"}),
    "rimeo-ml-asymmetric": ("rimeo-ml", {"obs_model": "asymmetric"}),
    "rimeo-ml-oracle": ("rimeo-ml-oracle", {"reliability": [0.8, 0.7, 0.9]}),
    "rimeo-ml-labelled": ("rimeo-ml", {}),
    "rimeo-ml-calibrated": ("rimeo-ml", {"confidence_model": "calibrated"}),
}
#: kinds given labelled steps (``calibrate``: session 1's observations as the truth of
#: session 2's) before their first session
LABELLED = ("rimeo-ml-labelled", "rimeo-ml-calibrated")


def tiny_mdp() -> TabularMDP:
    """4 states, 3 actions, 3 reward and 3 observation features, discount 0.9."""
    rng = np.random.default_rng(18)
    S, A = 4, 3
    allowed = np.ones((S, A), dtype=bool)
    allowed[0, 2] = allowed[3, 1] = False
    T = rng.dirichlet(np.ones(S), size=(S, A)) * allowed[..., None]
    phi = rng.normal(size=(S, A, 3))
    psi = (rng.random((S, A, 3)) < 0.5).astype(float)
    return TabularMDP(T, phi, np.full(S, 0.25), 0.9, obs_features=psi, allowed=allowed)


def sessions(mdp: TabularMDP) -> list[list[NoisyTrajectory]]:
    """Three sessions of three noisy trajectories of 4 steps (random valid pairs)."""
    rng = np.random.default_rng(7)
    pairs = mdp.valid_pairs.numpy()
    out = []
    for _ in range(3):
        batch = []
        for _ in range(3):
            idx = rng.integers(len(pairs), size=4)
            conf = rng.uniform(0.3, 1.0, size=4)
            conf[1] = np.nan
            batch.append(NoisyTrajectory(pairs[idx, 0].tolist(), pairs[idx, 1].tolist(),
                                         conf.tolist()))
        out.append(batch)
    return out


def main(out: Path) -> None:
    mdp = tiny_mdp()
    data = sessions(mdp)
    for i, batch in enumerate(data):
        save_trajectories(out / f"session{i + 1}.jsonl", batch)
    for kind, (method, options) in KINDS.items():
        learner = make_learner(method, mdp, seed=4, **options)
        if kind in LABELLED:
            learner.calibrate(data[1], data[0])
        learner.session(data[0])
        learner.session(data[1])
        learner.save(out / f"{kind}.npz")
        res = learner.session(data[2])
        np.savez(out / f"{kind}.next.npz", theta=res.theta.numpy(),
                 policy=res.policy.numpy(),
                 **{f"state/{k}": v.numpy() for k, v in learner.state.items()})


if __name__ == "__main__":
    torch.set_num_threads(1)
    main(Path(sys.argv[1]))
