"""Tabular MDPs: validated containers and factored builders.

A :class:`TabularMDP` holds everything the rest of rimeo_ppl needs about the expert's
(incomplete) MDP ``<S, A, T>`` plus the feature maps used for the reward
(``phi``, Section 3) and for the observation model (``psi``, Section 4 of the paper).

All arrays are stored as float64 torch tensors (``allowed`` as bool).  Transitions are
kept dense ``[S, A, S]`` for small MDPs, or as a sparse COO tensor when one is given
(large MDPs: a dense 10,000-state model would not fit in memory); every consumer goes
through :meth:`TabularMDP.expected_next` and :meth:`TabularMDP.push_forward`, which
hide the difference.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import warnings
from collections.abc import Callable, Hashable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from .data import rollout
from .errors import MDPValidationError
from .validate import (
    DTYPE,
    MAX_HORIZON,
    PROB_TOL,
    RENORMALIZE_ABOVE,
    MDPBase,
    as_tensor,
    bool_mask,
    check_finite,
    check_horizon,
    check_mdp,
    check_policy_values,
    dense,
    distribution,
    mdp_type_error,
    positive_int,
    prob_tol,
    real_scalar,
    stochastic_rows,
)

# Names other modules still import from here (issue 18: the lead points them to validate).
_check_finite, _dense, _positive_int, _real_scalar = check_finite, dense, positive_int, \
    real_scalar

__all__ = [
    "DTYPE",
    "FactoredMDP",
    "MAX_HORIZON",
    "MDPValidationError",
    "PROB_TOL",
    "TabularMDP",
    "as_tensor",
    "check_horizon",
    "check_mdp",
    "check_policy_values",
    "factored_mdp",
    "mdp_type_error",
]


def _renormalize_rows(T: torch.Tensor, row_sums: torch.Tensor,
                      allowed: torch.Tensor) -> torch.Tensor:
    """Divide the rows of allowed actions whose sum is off by more than round-off by their
    sum (already checked to be within the tolerance); other rows are kept bit for bit."""
    fix = allowed & ((row_sums - 1).abs() > RENORMALIZE_ABOVE)
    if not fix.any():
        return T
    div = torch.where(fix, row_sums, torch.ones_like(row_sums))
    if T.is_sparse:
        i = T.indices()
        return torch.sparse_coo_tensor(i, T.values() / div[i[0], i[1]], T.shape).coalesce()
    return T / div[..., None]


def _transitions(transitions, allowed, tol: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The checked, renormalized ``[S, A, S]`` transitions (an owned copy) and the
    ``[S, A]`` mask of allowed actions."""
    T = as_tensor(transitions, "transitions")
    if T.dim() != 3:
        raise MDPValidationError("transitions", "expected 3 dimensions [S, A, S]",
                                 value=tuple(T.shape))
    S, A, S2 = T.shape
    if S != S2 or S == 0 or A == 0:
        raise MDPValidationError("transitions", "expected shape [S, A, S] with S, A > 0",
                                 value=tuple(T.shape))
    # An owned copy: later changes to the caller's array must not bypass validation.
    T = T.detach().coalesce().clone() if T.is_sparse else T.detach().clone().contiguous()
    check_finite(T, "transitions")
    allowed_t = (torch.ones(S, A, dtype=torch.bool) if allowed is None
                 else bool_mask(allowed, "allowed", (S, A)))
    no_action = ~allowed_t.any(dim=1)
    if no_action.any():
        s = int(no_action.nonzero()[0, 0])
        raise MDPValidationError("allowed", "every state needs at least one allowed action",
                                 s, allowed_t[s].tolist())
    vals = T.values() if T.is_sparse else T
    if (vals < 0).any():
        pos = int((vals.reshape(-1) < 0).nonzero()[0, 0])
        idx = (tuple(int(i) for i in T.indices()[:, pos]) if T.is_sparse
               else tuple(int(i) for i in np.unravel_index(pos, T.shape)))
        raise MDPValidationError("transitions", "must be non-negative", idx,
                                 float(vals.reshape(-1)[pos]))
    row_sums = stochastic_rows(T, "transitions", "row of an allowed action", tol, allowed_t)
    return _renormalize_rows(T, row_sums, allowed_t), allowed_t


def _features(x, field: str, S: int, A: int, letter: str, binary: bool = False):
    """Feature maps ``[S, A, K]`` (an owned float64 copy): finite, ``K >= 1``, 0/1 if
    ``binary``."""
    f = dense(x, field)
    if f.dim() != 3 or tuple(f.shape[:2]) != (S, A):
        raise MDPValidationError(field, f"expected shape [{S}, {A}, {letter}]",
                                 value=tuple(f.shape))
    if f.shape[2] == 0:
        what = "observation feature" if binary else "reward feature"
        extra = ", or obs_features=None" if binary else ""
        raise MDPValidationError(field, f"need at least one {what} ({letter} >= 1){extra}",
                                 value=tuple(f.shape))
    if not binary:
        check_finite(f, field)
        return f
    nonbin = (f != 0) & (f != 1)  # NaN included
    if nonbin.any():
        idx = tuple(int(i) for i in nonbin.nonzero()[0])
        raise MDPValidationError(field, "must be binary (0 or 1)", idx, float(f[idx]))
    return f


def _discount_horizon(discount, horizon, S: int, A: int) -> tuple[float, int | None]:
    """``gamma`` in ``[0, 1]`` and ``None`` (needs ``gamma < 1``) or a checked horizon."""
    try:
        gamma = real_scalar(discount, "discount")
    except MDPValidationError as exc:
        raise MDPValidationError("discount", "must be a number in [0, 1]",
                                 value=discount) from exc
    if not (0.0 <= gamma <= 1.0) or not np.isfinite(gamma):
        raise MDPValidationError("discount", "must lie in [0, 1]", value=discount)
    if horizon is not None:
        return gamma, check_horizon(horizon, num_states=S, num_actions=A)
    if gamma >= 1.0:
        raise MDPValidationError("discount", "an infinite horizon (horizon=None) needs "
                                 "discount < 1", value=discount)
    return gamma, None


class TabularMDP(MDPBase):
    """A finite MDP with reward features and (optionally) observation features.

    Args:
        transitions: ``T[s, a, s'] = P(s' | s, a)``, shape ``[S, A, S]`` (dense array/tensor,
            or a sparse torch tensor for large MDPs: COO, or CSR/CSC/BSR/BSC converted to
            COO; hybrid sparse tensors are refused).  Rows of disallowed actions are
            ignored (they may be all zero).  Rows of allowed actions must sum to 1 within
            ``PROB_TOL`` (1e-6; ``4 eps`` of the dtype for half precision) and are then
            renormalized, in every dtype alike.
        reward_features: ``phi[s, a, k]``, shape ``[S, A, K]``; the reward is ``phi @ theta``.
        initial: ``p0[s]``, shape ``[S]``.
        discount: ``gamma`` in ``[0, 1]``.
        horizon: a positive int for a finite horizon ``H`` (trajectories of ``H`` pairs),
            or ``None`` for the infinite horizon (needs ``gamma < 1``).
        obs_features: optional binary ``psi[s, a, j]``, shape ``[S, A, M]`` (Section 4).
        allowed: optional boolean mask ``[S, A]`` of the actions available in each state
            (default: all).
        state_names, action_names, reward_feature_names, obs_feature_names: optional labels.

    Every array is copied (float64, CPU; ``allowed`` bool), so later changes to the
    caller's arrays do not reach the MDP; treat the attributes as read-only.

    Raises:
        MDPValidationError: naming the field, the index and the value of the first problem
            (including ``K = 0`` reward features, ``M = 0`` observation features and a
            horizon above ``MAX_HORIZON`` or with more than ``MAX_POLICY_ELEMENTS``
            policy entries).
    """

    def __init__(
        self,
        transitions,
        reward_features,
        initial,
        discount: float,
        horizon: int | None = None,
        obs_features=None,
        allowed=None,
        state_names: Sequence[str] | None = None,
        action_names: Sequence[str] | None = None,
        reward_feature_names: Sequence[str] | None = None,
        obs_feature_names: Sequence[str] | None = None,
    ):
        tol = prob_tol(transitions, initial)
        T, allowed_t = _transitions(transitions, allowed, tol)
        S, A = allowed_t.shape
        phi = _features(reward_features, "reward_features", S, A, "K")
        p0 = distribution(initial, "initial", S, tol)
        gamma, horizon = _discount_horizon(discount, horizon, S, A)
        psi = None if obs_features is None else _features(obs_features, "obs_features", S, A,
                                                          "M", binary=True)
        if psi is None and obs_feature_names is not None:
            raise MDPValidationError("obs_feature_names", "given without obs_features",
                                     value=obs_feature_names)
        self.transitions = T
        self.reward_features = phi
        self.initial = p0
        self.discount = gamma
        self.horizon = horizon
        self.obs_features = psi
        self.allowed = allowed_t
        self.state_names = _names(state_names, S, "state_names", "s")
        self.action_names = _names(action_names, A, "action_names", "a")
        self.reward_feature_names = _names(reward_feature_names, phi.shape[2],
                                           "reward_feature_names", "phi")
        self.obs_feature_names = (
            _names(obs_feature_names, psi.shape[2], "obs_feature_names", "psi")
            if psi is not None else []
        )
        self._build_operators()

    # ------------------------------------------------------------------ structure
    def _build_operators(self) -> None:
        S, A = self.num_states, self.num_actions
        T = self.transitions
        # Zero the rows of disallowed actions so that nothing leaks through them.
        mask = self.allowed.to(DTYPE)
        if T.is_sparse:
            idx, vals = T.indices(), T.values()
            keep = self.allowed[idx[0], idx[1]]
            idx, vals = idx[:, keep], vals[keep]
            flat_rows = idx[0] * A + idx[1]
            self._T_flat = torch.sparse_coo_tensor(
                torch.stack([flat_rows, idx[2]]), vals, (S * A, S),
                check_invariants=False).coalesce()
            self._T_flat_t = self._T_flat.t().coalesce()
            # CSR copies for the products: an order of magnitude faster than COO on CPU.
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message="Sparse CSR tensor support")
                self._T_csr = self._T_flat.to_sparse_csr()
                self._T_csr_t = self._T_flat_t.to_sparse_csr()
            self.is_sparse = True
        else:
            self._T_flat = (T * mask[..., None]).reshape(S * A, S)
            self._T_flat_t = None
            self._T_csr = self._T_csr_t = None
            self.is_sparse = False
        pairs = self.allowed.nonzero()
        self.valid_pairs = pairs  # [P, 2] (state, action), row-major order
        pair_index = torch.full((S, A), -1, dtype=torch.long)
        pair_index[pairs[:, 0], pairs[:, 1]] = torch.arange(pairs.shape[0])
        self.pair_index = pair_index

    @property
    def num_states(self) -> int:
        return int(self.transitions.shape[0])

    @property
    def num_actions(self) -> int:
        return int(self.transitions.shape[1])

    @property
    def num_reward_features(self) -> int:
        return int(self.reward_features.shape[2])

    @property
    def num_obs_features(self) -> int:
        return 0 if self.obs_features is None else int(self.obs_features.shape[2])

    @property
    def num_pairs(self) -> int:
        """Number of valid (allowed) state-action pairs."""
        return int(self.valid_pairs.shape[0])

    @property
    def dtype(self) -> torch.dtype:
        return self.reward_features.dtype

    def dense_transitions(self) -> torch.Tensor:
        """``[S, A, S]`` dense transitions with disallowed rows zeroed."""
        if self.is_sparse:
            return self._T_flat.to_dense().reshape(self.num_states, self.num_actions, -1)
        return self._T_flat.reshape(self.num_states, self.num_actions, -1)

    def expected_next(self, values: torch.Tensor) -> torch.Tensor:
        """``sum_s' T(s' | s, a) V(s')`` for ``V`` ``[..., S]``; returns ``[..., S, A]``."""
        return self._expected_next(self._operand(values, "values", (self.num_states,)))

    def _operand(self, x, field: str, trailing: tuple) -> torch.Tensor:
        """A finite tensor ``[..., *trailing]`` of the MDP's dtype (dense)."""
        if not torch.is_tensor(x) or x.dim() < len(trailing) or \
                tuple(x.shape[x.dim() - len(trailing):]) != trailing:
            dims = ", ".join(str(d) for d in trailing)
            raise MDPValidationError(field, f"expected a tensor [..., {dims}]",
                                     value=tuple(getattr(x, "shape", ())))
        x = x.to_dense() if x.is_sparse else x
        x = x if x.dtype == self.dtype else x.to(self.dtype)
        check_finite(x, field, locate=False)
        return x

    def _expected_next(self, values: torch.Tensor) -> torch.Tensor:
        """:meth:`expected_next` without the checks (for the planning loops)."""
        S, A = self.num_states, self.num_actions
        batch = values.shape[:-1]
        v = values.reshape(-1, S).t()  # [S, B]
        if self.is_sparse:
            out = self._T_csr @ v
        else:
            out = self._T_flat @ v
        return out.t().reshape(*batch, S, A)

    def push_forward(self, pair_mass: torch.Tensor) -> torch.Tensor:
        """``sum_{s,a} m(s, a) T(s' | s, a)`` for ``m`` of shape ``[..., S, A]``; ``[..., S]``."""
        return self._push_forward(self._operand(pair_mass, "pair_mass",
                                                (self.num_states, self.num_actions)))

    def _push_forward(self, pair_mass: torch.Tensor) -> torch.Tensor:
        """:meth:`push_forward` without the checks (for the planning loops)."""
        S, A = self.num_states, self.num_actions
        batch = pair_mass.shape[:-2]
        m = pair_mass.reshape(-1, S * A)  # [B, SA]
        if self.is_sparse:
            out = (self._T_csr_t @ m.t()).t()
        else:
            out = m @ self._T_flat
        return out.reshape(*batch, S)

    def rewards(self, theta: torch.Tensor) -> torch.Tensor:
        """``r = phi @ theta``: ``[S, A]`` for ``theta [K]``, ``[B, S, A]`` for ``[B, K]``."""
        theta = self.check_theta(theta)
        r = torch.einsum("sak,...k->...sa", self.reward_features, theta)
        if not bool(torch.isfinite(r.detach()).all()):
            raise MDPValidationError(
                "theta", "the rewards phi @ theta overflow (not finite): scale theta down",
                value=float(theta.detach().abs().max()))
        return r

    def check_theta(self, theta) -> torch.Tensor:
        """``theta`` as a float64 ``[K]`` or ``[B, K]`` tensor (autograd kept); finite."""
        theta = as_tensor(theta, "theta", self.dtype)
        if theta.is_sparse:
            theta = theta.to_dense()
        K = self.num_reward_features
        if theta.dim() not in (1, 2) or theta.shape[-1] != K:
            raise MDPValidationError("theta", f"expected shape [{K}] or [B, {K}]",
                                     value=tuple(theta.shape))
        check_finite(theta, "theta", locate=False)
        return theta

    def with_horizon(self, horizon: int | None) -> TabularMDP:
        """The same MDP with another horizon (checked like the constructor's; the other,
        already checked, arrays are shared: they are read-only)."""
        other = copy.copy(self)
        _, other.horizon = _discount_horizon(self.discount, horizon, self.num_states,
                                             self.num_actions)
        return other

    def fingerprint(self) -> str:
        """A SHA-256 digest of the arrays and constants that define this MDP."""
        h = hashlib.sha256()
        # Transitions in one canonical form, whatever the storage (dense or sparse): the
        # non-zero entries of the masked [S*A, S] matrix in row-major order.
        if self.is_sparse:
            flat = self._T_flat.coalesce()
            idx, vals = flat.indices(), flat.values()
            keep = vals != 0
            idx, vals = idx[:, keep], vals[keep]
        else:
            idx = self._T_flat.nonzero().t()
            vals = self._T_flat[idx[0], idx[1]]
        h.update(str((self.num_states, self.num_actions)).encode())
        h.update(idx.contiguous().numpy().tobytes())
        h.update(vals.contiguous().numpy().tobytes())
        for t in (self.reward_features, self.initial, self.allowed,
                  self.obs_features if self.obs_features is not None else torch.zeros(0)):
            h.update(str(tuple(t.shape)).encode())
            h.update(t.contiguous().numpy().tobytes())
        h.update(repr((self.discount, self.horizon)).encode())
        return h.hexdigest()

    def __repr__(self) -> str:
        return (f"TabularMDP(S={self.num_states}, A={self.num_actions}, "
                f"K={self.num_reward_features}, M={self.num_obs_features}, "
                f"pairs={self.num_pairs}, discount={self.discount}, horizon={self.horizon}"
                f"{', sparse' if self.is_sparse else ''})")

    def rollout(self, policy: torch.Tensor, num_trajectories: int, length: int,
                seed=None, initial=None):
        """Sample ground-truth trajectories; see :func:`rimeo_ppl.data.rollout`."""
        return rollout(self, policy, num_trajectories, length, seed, initial)


def _names(names, n: int, field: str, prefix: str) -> list[str]:
    if names is None:
        return [f"{prefix}{i}" for i in range(n)]
    if isinstance(names, (str, bytes)) or not isinstance(names, Iterable):
        raise MDPValidationError(field, "expected a sequence of names",
                                 value=type(names).__name__ if not isinstance(
                                     names, (str, bytes)) else names)
    names = [str(x) for x in names]
    if len(names) != n:
        raise MDPValidationError(field, f"expected {n} names", value=len(names))
    return names


# ---------------------------------------------------------------------- factored
@dataclass(frozen=True)
class FactoredMDP:
    """A :class:`TabularMDP` built from named factors, with the state bookkeeping.

    Attributes:
        mdp: the tabular MDP over the reachable states.
        factor_names: the factor names, in order.
        states: one tuple of factor values per state index.
        index: the inverse map, factor-value tuple -> state index.
    """

    mdp: TabularMDP
    factor_names: tuple[str, ...]
    states: tuple[tuple, ...]
    index: Mapping[tuple, int]

    def state(self, i: int) -> dict[str, Hashable]:
        """The factor values of state ``i`` as a dict."""
        if isinstance(i, (bool, np.bool_)) or not isinstance(i, (int, np.integer)) \
                or not 0 <= i < len(self.states):
            raise MDPValidationError("i", f"expected a state index in [0, {len(self.states)})",
                                     value=i)
        return dict(zip(self.factor_names, self.states[i]))

    def state_index(self, **values) -> int:
        """The index of the state with the given factor values."""
        missing = [n for n in self.factor_names if n not in values]
        extra = sorted(set(values) - set(self.factor_names))
        if missing or extra:
            raise MDPValidationError("state", f"expected exactly the factors "
                                     f"{list(self.factor_names)} (missing {missing}, "
                                     f"unknown {extra})", value=values)
        key = tuple(values[n] for n in self.factor_names)
        try:
            known = key in self.index
        except TypeError as exc:  # an unhashable factor value
            raise MDPValidationError("state", f"unhashable factor value ({exc})",
                                     value=values) from exc
        if not known:
            raise MDPValidationError("state", "not a reachable state", value=values)
        return self.index[key]


def factored_mdp(
    factors: Mapping[str, Sequence[Hashable]],
    actions: Sequence[str],
    dynamics: Callable[[dict, str], Sequence[tuple[float, dict]]],
    reward_features: Callable[[dict, str], Sequence[float]],
    *,
    discount: float,
    horizon: int | None = None,
    allowed: Callable[[dict, str], bool] | None = None,
    obs_features: Callable[[dict, str], Sequence[float]] | None = None,
    valid: Callable[[dict], bool] | None = None,
    start: Sequence[Mapping[str, Hashable]] | None = None,
    initial: str | Callable[[dict], float] = "uniform",
    reward_feature_names: Sequence[str] | None = None,
    obs_feature_names: Sequence[str] | None = None,
) -> FactoredMDP:
    """Build a :class:`TabularMDP` from a product of named factors.

    The state set is the product of the factor value lists, filtered by ``valid``, and
    restricted to the states reachable from ``start`` (default: every valid state) under
    the allowed actions.  ``dynamics(state, action)`` returns ``[(prob, next_state), ...]``
    (probabilities for the same next state are added); ``reward_features`` and
    ``obs_features`` map ``(state, action)`` to a feature vector.  ``initial`` is
    ``"uniform"`` over the reachable states, ``"start"`` (uniform over ``start``) or a
    function giving an unnormalized weight per state.
    """
    names, actions = _check_factors(factors, actions)
    allowed = allowed or (lambda s, a: True)
    all_states = [dict(zip(names, vals)) for vals in itertools.product(*factors.values())]
    if valid is not None:
        all_states = [s for s in all_states if valid(s)]
    key = lambda s: tuple(s[n] for n in names)  # noqa: E731
    valid_keys = {key(s) for s in all_states}
    roots = [dict(s) for s in start] if start is not None else all_states
    for r in roots:
        if any(n not in r for n in names) or key(r) not in valid_keys:
            raise MDPValidationError("start", "not a valid state", value=r)
    order, succ = _reachable(names, actions, dynamics, allowed, [key(r) for r in roots],
                             valid_keys)
    # Canonical order: the product order of the factor values (independent of the BFS).
    position = {key(s): i for i, s in enumerate(all_states)}
    order.sort(key=position.__getitem__)
    index = {k: i for i, k in enumerate(order)}
    S, A = len(order), len(actions)
    T = np.zeros((S, A, S))
    allow = np.zeros((S, A), dtype=bool)
    phi_rows, psi_rows = [], []
    for i, k in enumerate(order):
        st = dict(zip(names, k))
        for j, a in enumerate(actions):
            if a in succ[k]:
                allow[i, j] = True
                for p, nk in succ[k][a]:
                    T[i, j, index[nk]] += p
            phi_rows.append(_feature_row(reward_features, st, a, "reward_features"))
            if obs_features is not None:
                psi_rows.append(_feature_row(obs_features, st, a, "obs_features"))
    phi = _stack_rows(phi_rows, "reward_features").reshape(S, A, -1)
    psi = (_stack_rows(psi_rows, "obs_features").reshape(S, A, -1)
           if obs_features is not None else None)
    p0 = _factored_initial(initial, [dict(zip(names, k)) for k in order],
                           [index[key(r)] for r in roots])
    state_names = [",".join(f"{n}={v}" for n, v in zip(names, k)) for k in order]
    mdp = TabularMDP(T, phi, p0, discount, horizon, obs_features=psi, allowed=allow,
                     state_names=state_names, action_names=actions,
                     reward_feature_names=reward_feature_names,
                     obs_feature_names=obs_feature_names)
    return FactoredMDP(mdp, names, tuple(order), index)


def _check_factors(factors, actions) -> tuple[tuple[str, ...], list]:
    """The factor names and the action list of :func:`factored_mdp`, checked."""
    if not isinstance(factors, Mapping):
        raise MDPValidationError("factors", "expected a mapping name -> list of values",
                                 value=type(factors).__name__)
    names = tuple(factors)
    if not names:
        raise MDPValidationError("factors", "need at least one factor")
    for n, vals in factors.items():
        if isinstance(vals, (str, bytes)) or not isinstance(vals, Iterable):
            raise MDPValidationError(f"factors[{n!r}]", "expected a list of values",
                                     value=vals)
    if isinstance(actions, (str, bytes)) or not isinstance(actions, Iterable):
        raise MDPValidationError("actions", "expected a list of action names", value=actions)
    actions = list(actions)
    if not actions:
        raise MDPValidationError("actions", "need at least one action")
    return names, actions


def _reachable(names, actions, dynamics, allowed, frontier: list[tuple], valid_keys: set
               ) -> tuple[list[tuple], dict]:
    """Breadth-first reachability under the allowed actions: the states reached (in BFS
    order) and their successors ``{state: {action: [(prob, next_state), ...]}}``."""
    order: list[tuple] = []
    seen: set[tuple] = set()
    succ: dict[tuple, dict[str, list[tuple[float, tuple]]]] = {}
    while frontier:
        nxt_frontier = []
        for k in frontier:
            if k in seen:
                continue
            seen.add(k)
            order.append(k)
            st = dict(zip(names, k))
            succ[k] = {}
            for a in actions:
                if not allowed(st, a):
                    continue
                outs = []
                for p, ns in _outcomes(dynamics, st, a, names):
                    nk = tuple(ns[n] for n in names)
                    if nk not in valid_keys:
                        raise MDPValidationError("dynamics", f"action {a!r} from {st} leads "
                                                 "to an invalid state", value=ns)
                    outs.append((real_scalar(p, "dynamics"), nk))
                    if nk not in seen:
                        nxt_frontier.append(nk)
                succ[k][a] = outs
        frontier = nxt_frontier
    return order, succ


def _factored_initial(initial, states: list[dict], roots: list[int]) -> np.ndarray:
    """The initial distribution of :func:`factored_mdp` over ``states`` (normalized)."""
    if initial == "uniform":
        p0 = np.ones(len(states))
    elif initial == "start":
        p0 = np.zeros(len(states))
        p0[roots] = 1.0
    elif callable(initial):
        p0 = np.array([real_scalar(initial(st), "initial") for st in states])
        if not np.all(np.isfinite(p0)) or (p0 < 0).any():
            raise MDPValidationError("initial", "weights must be finite and non-negative",
                                     value=p0[~np.isfinite(p0) | (p0 < 0)][0])
    else:
        raise MDPValidationError("initial", "expected 'uniform', 'start' or a function",
                                 value=initial)
    if p0.sum() <= 0:
        raise MDPValidationError("initial", "weights sum to zero")
    return p0 / p0.sum()


def _outcomes(dynamics, st: dict, a, names) -> list[tuple[Any, dict]]:
    """``dynamics(state, action)`` as a list of ``(prob, next_state)`` with dict states."""
    out = dynamics(dict(st), a)
    try:
        pairs = [tuple(x) for x in out]
    except TypeError as exc:
        raise MDPValidationError("dynamics", f"must return [(prob, next_state), ...] for "
                                 f"{st}, {a!r}", value=type(out).__name__) from exc
    for pr in pairs:
        if len(pr) != 2 or not isinstance(pr[1], Mapping) or any(n not in pr[1]
                                                                   for n in names):
            raise MDPValidationError("dynamics", f"must return [(prob, next_state), ...] "
                                     f"with next_state a dict of the factors {list(names)}, "
                                     f"for {st}, {a!r}", value=pr)
    return pairs


def _feature_row(fn, st: dict, a, field: str) -> np.ndarray:
    try:
        return np.asarray(fn(dict(st), a), dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise MDPValidationError(field, f"must return a numeric vector for {st}, {a!r} "
                                 f"({exc})") from exc


def _stack_rows(rows: list[np.ndarray], field: str) -> np.ndarray:
    sizes = {r.shape[0] for r in rows}
    if len(sizes) != 1:
        raise MDPValidationError(field, "every (state, action) must give a vector of the "
                                 "same length", value=sorted(sizes))
    return np.stack(rows)
