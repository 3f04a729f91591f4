"""Incremental IRL learners with one session API (Defn 3.1): RIMEO, RIFOM, RIMEO-Bayes,
robust MLIRL and the baselines."""

from __future__ import annotations

from ..errors import UnknownMethodError
from .base import IncrementalLearner, LearnerStateError, SessionResult
from .baselines import AIRL, I2RL, MLIRL, RobustI2RL
from .likelihood import OracleMLIRL, RobustMLIRL
from .robust import RIFOM, RIMEO, BayesianRIMEO, RobustIncrementalLearner

__all__ = [
    "AIRL",
    "I2RL",
    "LEARNER_CLASSES",
    "METHODS",
    "MLIRL",
    "OracleMLIRL",
    "RIFOM",
    "RIMEO",
    "RobustI2RL",
    "BayesianRIMEO",
    "IncrementalLearner",
    "LearnerStateError",
    "RobustIncrementalLearner",
    "RobustMLIRL",
    "SessionResult",
    "make_learner",
    "warm_up",
]

#: CLI method key -> learner class.
METHODS: dict[str, type[IncrementalLearner]] = {
    "rimeo": RIMEO,
    "rifom": RIFOM,
    "rimeo-bayes": BayesianRIMEO,
    "mlirl": MLIRL,
    "airl": AIRL,
    "i2rl": I2RL,
    "robust-oracle": RobustI2RL,
    "rimeo-ml": RobustMLIRL,
    "rimeo-ml-oracle": OracleMLIRL,
}

#: Class name -> class, for ``IncrementalLearner.load``.
LEARNER_CLASSES: dict[str, type[IncrementalLearner]] = {c.__name__: c for c in METHODS.values()}


def make_learner(method: str, mdp, *, seed: int = 0, **options) -> IncrementalLearner:
    """A learner by its method key (``rimeo``, ``rifom``, ``rimeo-bayes``, ...); an unknown
    key raises :class:`~rimeo_ppl.errors.UnknownMethodError` (also a ``KeyError``)."""
    if not isinstance(method, str) or method not in METHODS:
        raise UnknownMethodError("method", f"unknown method; choose from "
                                 f"{', '.join(METHODS)}", value=method)
    return METHODS[method](mdp, seed=seed, **options)


def warm_up() -> None:
    """Pay the process's one-time costs now: the first ``torch.optim`` optimizer of a
    process imports ``torch._dynamo`` (1-4 s on 2 shared cores; torch's, once per
    process, ``benchmarks/first_call.py``), which the first session would pay otherwise.
    The experiment runner calls it before timing sessions."""
    import torch

    torch.optim.LBFGS([torch.zeros(1, requires_grad=True)])
