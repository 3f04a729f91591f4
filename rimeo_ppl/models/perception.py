"""Simulated perception: noisy observations of ground-truth trajectories (Eq. 6).

:func:`sample_observations` is the perception simulator behind every simulated domain and
converted problem (:meth:`rimeo_ppl.interop.TabularProblem.simulate`): one observed pair
per true step from the normalized Eq. 6 model, with its classifier confidence.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ..data import NoisyTrajectory, Trajectory, observed_batch
from ..mdp import TabularMDP
from ..seeding import Seed
from .observation import FeatureNoise

__all__ = ["sample_observations"]

#: Steps whose kernel rows are held at once when scoring the drawn observations.
_CELLS = 2**22


def sample_observations(mdp: TabularMDP, truth: Sequence[Trajectory], reliability,
                        seed: Seed = None) -> list[NoisyTrajectory]:
    """Draw one observed pair per ground-truth step from ``P(o | g)`` (Eq. 6, normalized:
    :class:`~rimeo_ppl.models.observation.FeatureNoise`), with the confidence ``k(o, g)``
    (the Eq. 6 kernel of the observed pair against the true one).

    Vectorized over all steps of all trajectories, ``O(steps P M)`` time and
    ``O(P M + 2^22)`` memory; deterministic for an int ``seed``
    (:mod:`rimeo_ppl.seeding`).  Ragged trajectory lengths are fine.
    """
    batch = observed_batch(mdp, truth, field="truth")
    model = FeatureNoise(None, reliability)
    g = batch.pairs[batch.mask]  # true pair of every real step
    o = model.sample(mdp, g, seed)
    block = max(1, _CELLS // max(mdp.num_pairs, 1))
    conf = torch.cat([model.log_kernel(mdp, o[i:i + block]).gather(
        -1, g[i:i + block, None]).squeeze(-1) for i in range(0, o.numel(), block)]).exp() \
        if o.numel() else o.new_zeros(0, dtype=batch.confidence.dtype)
    obs_s = torch.zeros_like(batch.pairs).masked_scatter_(batch.mask, mdp.valid_pairs[o, 0])
    obs_a = torch.zeros_like(batch.pairs).masked_scatter_(batch.mask, mdp.valid_pairs[o, 1])
    obs_c = torch.ones_like(batch.confidence).masked_scatter_(batch.mask, conf)
    return [NoisyTrajectory(obs_s[i, :L], obs_a[i, :L], obs_c[i, :L])
            for i, L in enumerate(batch.lengths.tolist())]
