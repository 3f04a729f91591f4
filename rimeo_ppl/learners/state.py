"""Typed learner state: one frozen dataclass per learner, made of checked statistics.

A field is an ``int`` (a count or the horizon code), a tensor declared with
:func:`tensor` (its shape in named dimensions and its value rule), or a statistic of
:mod:`rimeo_ppl.inference` (``check(mdp, prefix)``; its arrays are its tensor fields, or
``to_arrays()`` / ``from_arrays()`` where it has them, the observation families'
contract).  :meth:`LearnerState.to_arrays` names the arrays ``field`` and
``field_subfield``; :meth:`LearnerState.from_arrays` rebuilds a state of the same kind
from them, the receiver as the template (so a family's statistics come back as the
family's own type).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any

import torch

from ..errors import LearnerStateError, RimeoError
from ..inference.counts import BetaReliability, FeatureFrequencyStats
from ..inference.em import EMStatistics
from ..inference.ohat import ConfidenceStats, ConstraintTable
from ..inference.statistic import check_array
from ..mdp import TabularMDP

__all__ = ["AIRLState", "BayesState", "FamilyMLState", "I2RLState", "LearnerState",
           "LikelihoodState", "MLIRLState", "RIFOMState", "RIMEOState", "RobustState",
           "count_rows", "tensor"]


def tensor(shape: str, rule: str = "finite") -> Any:
    """A tensor field of ``shape`` (comma-separated: ``K``, ``M``, ``S``, ``A``, ``P``,
    ``2M``, ``H`` the count rows; ``""`` a scalar; ``"family"`` the observation family's
    statistics, checked by the learner) whose values follow ``rule``
    (:data:`~rimeo_ppl.inference.statistic.RULES`)."""
    return field(metadata={"shape": shape, "rule": rule})


def _arrays_of(stat) -> dict[str, torch.Tensor]:
    if hasattr(stat, "to_arrays"):
        return stat.to_arrays()
    return {f.name: getattr(stat, f.name) for f in fields(stat)
            if torch.is_tensor(getattr(stat, f.name))}


def count_rows(mdp: TabularMDP, horizon: int) -> int:
    """Rows of a time-indexed count table ``[H, S, A]`` for a horizon code: the planning
    horizon, 1 if it is infinite, 0 while the demonstration horizon is not fixed."""
    if horizon < 0:
        return mdp.horizon or 1
    return horizon or (mdp.horizon or 0)


@dataclass(frozen=True, kw_only=True, eq=False)
class LearnerState:
    """What every learner keeps: the horizon code (``-1`` the MDP's own, ``0`` not fixed
    yet, ``H``), the session and trajectory counts and ``theta`` ``[K]``."""

    horizon: int
    num_sessions: int = 0
    num_trajectories: int = 0
    theta: torch.Tensor = tensor("K")

    def count_rows(self, mdp: TabularMDP) -> int:
        """:func:`count_rows` of this state's horizon code."""
        return count_rows(mdp, self.horizon)

    def to_arrays(self) -> dict[str, torch.Tensor]:
        """The state as named arrays (ints as 0-d int64 tensors)."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, int):
                out[f.name] = torch.tensor(v)
            elif torch.is_tensor(v):
                out[f.name] = v
            else:
                out.update({f"{f.name}_{k}": a for k, a in _arrays_of(v).items()})
        return out

    def from_arrays(self, arrays: dict[str, torch.Tensor]) -> LearnerState:
        """A state like this one (the template) from :meth:`to_arrays`'s arrays; raises
        :class:`LearnerStateError` for missing or unexpected names and foreign dtypes."""
        ref = self.to_arrays()
        missing, extra = sorted(set(ref) - set(arrays)), sorted(set(arrays) - set(ref))
        if missing or extra:
            raise LearnerStateError(f"state arrays missing {missing}, unexpected {extra}",
                                    field="state")
        for name, value in arrays.items():
            check_array(f"state/{name}", value, tuple(value.shape), dtype=ref[name].dtype)
        return self._build(arrays)

    def _build(self, arrays: dict[str, torch.Tensor]) -> LearnerState:
        values = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, int):
                if arrays[f.name].dim():
                    raise LearnerStateError(f"state/{f.name}: expected a scalar",
                                            field=f"state/{f.name}")
                values[f.name] = int(arrays[f.name])
            elif torch.is_tensor(v):
                values[f.name] = arrays[f.name]
            else:
                sub = {k: arrays[f"{f.name}_{k}"] for k in _arrays_of(v)}
                try:
                    values[f.name] = (type(v).from_arrays(sub) if hasattr(v, "from_arrays")
                                      else replace(v, **sub))
                except RimeoError as exc:
                    raise LearnerStateError(f"state/{f.name}: {exc}",
                                            field=f"state/{f.name}") from None
        return replace(self, **values)

    def detached(self) -> LearnerState:
        """A copy that shares no tensor with this state (or with autograd)."""
        return self._build({k: v.detach().clone() for k, v in self.to_arrays().items()})

    def check(self, mdp: TabularMDP) -> None:
        """Raise :class:`LearnerStateError` unless every field fits ``mdp``: counts
        non-negative, ``num_trajectories >= num_sessions``, tensors of their declared
        shapes and rules, each statistic by its own check."""
        for name in ("num_sessions", "num_trajectories"):
            if getattr(self, name) < 0:
                raise LearnerStateError(f"state/{name}: values must be non-negative (got "
                                        f"{getattr(self, name)})", field=f"state/{name}")
        if self.num_trajectories < self.num_sessions:
            raise LearnerStateError(f"num_trajectories={self.num_trajectories} is less "
                                    f"than num_sessions={self.num_sessions}",
                                    field="state/num_trajectories")
        M = mdp.num_obs_features
        dims = {"K": mdp.num_reward_features, "M": M, "S": mdp.num_states,
                "A": mdp.num_actions, "P": mdp.num_pairs, "2M": 2 * M,
                "H": self.count_rows(mdp)}
        for f in fields(self):
            v, where = getattr(self, f.name), f"state/{f.name}"
            shape = f.metadata.get("shape")
            if shape == "family":
                continue
            if shape is not None:
                check_array(where, v, tuple(dims[d] for d in shape.split(",") if d),
                            f.metadata["rule"])
            elif not isinstance(v, int):
                v.check(mdp, where + "_")


@dataclass(frozen=True, kw_only=True, eq=False)
class I2RLState(LearnerState):
    feature_expectations: torch.Tensor = tensor("K")


@dataclass(frozen=True, kw_only=True, eq=False)
class MLIRLState(LearnerState):
    counts: torch.Tensor = tensor("H,S,A", "nonneg")


@dataclass(frozen=True, kw_only=True, eq=False)
class AIRLState(LearnerState):
    h: torch.Tensor = tensor("S")


@dataclass(frozen=True, kw_only=True, eq=False)
class RobustState(LearnerState):
    """The robust learners' ``alpha_{1:i}``: ``P*``, ``phi_hat^{1:i}`` and O-hat's sums."""

    reliability: torch.Tensor = tensor("M", "unit")
    feature_expectations: torch.Tensor = tensor("K")
    conf: ConfidenceStats


@dataclass(frozen=True, kw_only=True, eq=False)
class RIMEOState(RobustState):
    constraint: ConstraintTable


@dataclass(frozen=True, kw_only=True, eq=False)
class RIFOMState(RobustState):
    freq: FeatureFrequencyStats


@dataclass(frozen=True, kw_only=True, eq=False)
class BayesState(RobustState):
    beta: BetaReliability
    conf_quadratic: torch.Tensor = tensor("2M,2M")
    conf_linear: torch.Tensor = tensor("2M")


@dataclass(frozen=True, kw_only=True, eq=False)
class LikelihoodState(LearnerState):
    """rimeo-ml with the Eq. 6 reliabilities: the blended E-step statistics, the
    confidence scale, RIMEO's table (``obs_step="maxent"``) and the labelled steps'
    complete-data statistics."""

    reliability: torch.Tensor = tensor("M", "unit")
    em: EMStatistics
    scale: torch.Tensor = tensor("", "nonneg")
    constraint: ConstraintTable
    labelled_statistics: torch.Tensor = tensor("family")
    labelled_steps: torch.Tensor = tensor("", "nonneg")

    def check(self, mdp: TabularMDP) -> None:
        super().check(mdp)
        check_array("state/em_counts", self.em.counts,
                    (self.count_rows(mdp), mdp.num_states, mdp.num_actions), "nonneg")

    #: Array names of format 2 that this state names otherwise; arrays format 2 files
    #: saved before the labelled steps (issue 19) lack.
    V2_NAMES = {"counts": "em_counts", "conf_quadratic": "em_conf_quadratic",
                "conf_linear": "em_conf_linear", "conf_square": "em_conf_square",
                "conf_steps": "em_conf_steps"}
    V2_DEFAULTS = ("labelled_statistics", "labelled_steps")


@dataclass(frozen=True, kw_only=True, eq=False)
class FamilyMLState(LearnerState):
    """rimeo-ml with any observation family: expected counts, the family's parameters
    and blended statistics, and the labelled steps' statistics."""

    reliability: torch.Tensor = tensor("M", "unit")
    counts: torch.Tensor = tensor("H,S,A", "nonneg")
    obs_parameters: torch.Tensor = tensor("family")
    obs_statistics: Any = tensor("family")
    labelled_statistics: Any = tensor("family")
    labelled_steps: torch.Tensor = tensor("", "nonneg")
