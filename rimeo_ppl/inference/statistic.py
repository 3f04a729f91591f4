"""The check every stored statistic runs on its arrays (learner state, ``load``).

A statistic kept in a learner's state (:mod:`rimeo_ppl.learners.state`) is an immutable
object with tensor fields and ``check(mdp, prefix)``, which calls :func:`check_array` on
each field (named ``prefix + field`` in its errors).
"""

from __future__ import annotations

import torch

from ..errors import LearnerStateError
from ..mdp import DTYPE

__all__ = ["RULES", "check_array"]

#: What the values of an array may be (every float array must also be finite).
RULES = {"finite": "finite", "nonneg": "non-negative", "positive": "positive",
         "unit": "in [0, 1]"}


def check_array(where: str, value, shape: tuple[int, ...], rule: str = "finite",
                dtype: torch.dtype = DTYPE) -> None:
    """Raise :class:`LearnerStateError` naming ``where`` unless ``value`` is a tensor of
    ``dtype`` and ``shape`` whose values follow ``rule`` (one of :data:`RULES`)."""
    if not torch.is_tensor(value):
        raise LearnerStateError(f"{where}: expected a tensor", field=where)
    if value.dtype != dtype:
        raise LearnerStateError(f"{where}: dtype {value.dtype}, expected {dtype}", field=where)
    if tuple(value.shape) != tuple(shape):
        raise LearnerStateError(f"{where}: shape {tuple(value.shape)}, expected "
                                f"{tuple(shape)}", field=where)
    if value.is_floating_point() and not torch.isfinite(value).all():
        raise LearnerStateError(f"{where}: values must be finite", field=where)
    bad = {"finite": None, "nonneg": value < 0, "positive": value <= 0,
           "unit": (value < 0) | (value > 1)}[rule]
    if bad is not None and bool(bad.any()):
        v = value[bad][0].item() if value.dim() else value.item()
        raise LearnerStateError(f"{where}: values must be {RULES[rule]} (got {v!r})",
                                field=where)
