"""Eq. 7 statistics: the running confidence average ``O-hat`` and the ``(o, g-hat)`` table.

* :class:`ConfidenceStats` -- per observed pair ``o``, the sum and count of its confidence
  scores over every session so far: ``O-hat(o) = sums[o] / counts[o]`` (Eq. 7).  ``O(P)``.
* :class:`ConstraintTable` -- the ``(o, g-hat)`` combinations that occurred, with their
  step counts and confidence sums: the constraints of the MaxEnt program (Eq. 8), held as
  sparse counts keyed by the pair of indices (``O(distinct combinations)``, bounded by the
  data, never ``[P, P]``).

Both are immutable: ``update``/``add`` return a new object, which a learner keeps as part of
its state.  Steps without a confidence score (NaN) add nothing to either.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..data import DataValidationError, ObservedBatch
from ..errors import MDPValidationError
from ..validate import DTYPE

__all__ = ["ConfidenceStats", "ConstraintTable"]


def _scored_steps(batch: ObservedBatch) -> tuple[torch.Tensor, torch.Tensor]:
    """Observed pairs and confidences of the real steps that have a score."""
    have = batch.has_confidence
    bad = have & ~((batch.confidence > 0) & (batch.confidence <= 1))
    if bad.any():
        n, t = (int(i) for i in bad.nonzero()[0])
        raise DataValidationError(f"trajectories[{n + batch.offset}].confidence",
                                  "must be in (0, 1]", t, float(batch.confidence[n, t]))
    return batch.pairs[have], batch.confidence[have]


@dataclass(frozen=True, eq=False)
class ConfidenceStats:
    """Running sums for ``O-hat`` (Eq. 7).

    Attributes:
        sums: ``[P]`` summed confidence per observed pair.
        counts: ``[P]`` number of scored steps per observed pair (float64).
    """

    sums: torch.Tensor
    counts: torch.Tensor

    @classmethod
    def empty(cls, num_pairs: int) -> ConfidenceStats:
        if int(num_pairs) <= 0:
            raise MDPValidationError("num_pairs", "must be positive", value=num_pairs)
        z = torch.zeros(int(num_pairs), dtype=DTYPE)
        return cls(z, z.clone())

    @property
    def observed(self) -> torch.Tensor:
        """``[P]`` bool: pairs with at least one score (where ``O-hat`` is defined)."""
        return self.counts > 0

    def update(self, batch: ObservedBatch) -> ConfidenceStats:
        """Add a batch's scored steps; returns a new statistic."""
        o, c = _scored_steps(batch)
        return ConfidenceStats(self.sums.index_add(0, o, c),
                               self.counts.index_add(0, o, torch.ones_like(c)))

    def o_hat(self, fill: float = 0.0) -> torch.Tensor:
        """``O-hat(o)`` (Eq. 7), ``[P]``; ``fill`` where ``o`` has no score yet."""
        safe = torch.where(self.observed, self.counts, torch.ones_like(self.counts))
        return torch.where(self.observed, self.sums / safe,
                           torch.full_like(self.sums, float(fill)))


@dataclass(frozen=True, eq=False)
class ConstraintTable:
    """Sparse counts of the ``(o, g-hat)`` combinations behind the Eq. 8 constraints.

    Attributes:
        keys: ``[C]`` sorted ``o * P + g`` (``P`` valid pairs).
        counts: ``[C]`` scored steps with that combination.
        conf_sums: ``[C]`` their summed confidence.
        num_pairs: ``P``.
    """

    keys: torch.Tensor
    counts: torch.Tensor
    conf_sums: torch.Tensor
    num_pairs: int

    @classmethod
    def empty(cls, num_pairs: int) -> ConstraintTable:
        z = torch.zeros(0, dtype=DTYPE)
        return cls(torch.zeros(0, dtype=torch.long), z, z.clone(), int(num_pairs))

    def add(self, batch: ObservedBatch, ground_truth: torch.Tensor) -> ConstraintTable:
        """Add the scored steps of ``batch`` with estimated ground truth ``[N, T]``."""
        have = batch.has_confidence
        _, c = _scored_steps(batch)
        new = batch.pairs[have] * self.num_pairs + ground_truth[have]
        return self.merge(ConstraintTable(new, torch.ones_like(c), c, self.num_pairs))

    def merge(self, other: ConstraintTable) -> ConstraintTable:
        keys, inverse = torch.unique(torch.cat([self.keys, other.keys]), return_inverse=True)
        z = self.counts.new_zeros(keys.shape[0])
        counts = z.index_add(0, inverse, torch.cat([self.counts, other.counts]))
        sums = z.index_add(0, inverse, torch.cat([self.conf_sums, other.conf_sums]))
        return ConstraintTable(keys, counts, sums, self.num_pairs)

    @property
    def observed(self) -> torch.Tensor:
        """``[C]`` observed pair of each combination."""
        return self.keys // self.num_pairs

    @property
    def ground_truth(self) -> torch.Tensor:
        """``[C]`` estimated ground truth of each combination."""
        return self.keys % self.num_pairs

    def mean_confidence(self) -> torch.Tensor:
        """``[C]`` O-hat restricted to the steps of each combination."""
        return self.conf_sums / self.counts
