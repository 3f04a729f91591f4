"""Tabular MDPs: validated containers, factored builders and policy rollouts.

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

import hashlib
import itertools
import warnings
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

DTYPE = torch.float64
PROB_TOL = 1e-8
#: Looser tolerance for probabilities given in single (or lower) precision, which cannot
#: sum to 1 within 1e-8; such inputs are renormalized after the check.
PROB_TOL_LOW_PRECISION = 1e-6

__all__ = [
    "DTYPE",
    "FactoredMDP",
    "MDPValidationError",
    "TabularMDP",
    "as_tensor",
    "factored_mdp",
    "rollout",
]


class MDPValidationError(ValueError):
    """Invalid input, naming the offending field, index and value.

    ``MDPValidationError(text)`` with a single argument rebuilds an error from its full
    message (what ``pickle`` and ``pyro.poutine.trace`` do); ``field``, ``index`` and
    ``value`` are then ``None`` unless restored (pickle restores them).
    """

    def __init__(self, field: str, message: str | None = None, index: Any = None,
                 value: Any = None):
        if message is None:
            ValueError.__init__(self, field)
            self.field = self.index = self.value = None
            return
        self.field = field
        self.index = index
        self.value = value
        where = f"{field}" if index is None else f"{field}[{_fmt_index(index)}]"
        text = f"{where}: {message}"
        if value is not None:
            text += f" (got {value!r})"
        super().__init__(text)


def _fmt_index(index: Any) -> str:
    if isinstance(index, tuple):
        return ", ".join(str(int(i)) if _is_int(i) else str(i) for i in index)
    return str(int(index)) if _is_int(index) else str(index)


def _is_int(x: Any) -> bool:
    return isinstance(x, (int, np.integer)) or (torch.is_tensor(x) and x.numel() == 1)


def as_tensor(x: Any, field: str, dtype: torch.dtype = DTYPE) -> torch.Tensor:
    """Convert numpy arrays, lists or tensors to a tensor of ``dtype`` (no copy if possible)."""
    if torch.is_tensor(x):
        if x.is_sparse:
            return x.coalesce().to(dtype)
        return x.to(dtype)
    try:
        arr = np.asarray(x)
    except Exception as exc:  # pragma: no cover - exotic inputs
        raise MDPValidationError(field, f"cannot convert to an array: {exc}") from exc
    if arr.dtype.kind not in "biuf":
        raise MDPValidationError(field, "ragged or non-numeric array", value=str(arr.dtype))
    return torch.as_tensor(arr).to(dtype)


def _low_precision(x: Any) -> bool:
    """Whether ``x`` holds floating-point data of less than double precision."""
    dt = getattr(x, "dtype", None)
    if dt is None:
        return False
    if torch.is_tensor(x):
        return x.is_floating_point() and torch.finfo(x.dtype).bits < 64
    return np.issubdtype(dt, np.floating) and np.finfo(dt).bits < 64


def _check_finite(t: torch.Tensor, field: str) -> None:
    vals = t.coalesce().values() if t.is_sparse else t
    bad = ~torch.isfinite(vals)
    if bad.any():
        if t.is_sparse:
            pos = int(bad.nonzero()[0, 0])
            idx = tuple(int(i) for i in t.coalesce().indices()[:, pos])
        else:
            idx = tuple(int(i) for i in bad.nonzero()[0])
        raise MDPValidationError(field, "must be finite", idx, float(vals[bad][0]))


def _check_shape(t: torch.Tensor, field: str, shape: tuple) -> None:
    if tuple(t.shape) != tuple(shape):
        raise MDPValidationError(field, f"expected shape {tuple(shape)}", value=tuple(t.shape))


class TabularMDP:
    """A finite MDP with reward features and (optionally) observation features.

    Args:
        transitions: ``T[s, a, s'] = P(s' | s, a)``, shape ``[S, A, S]`` (dense array/tensor,
            or a sparse COO torch tensor for large MDPs).  Rows of disallowed actions are
            ignored (they may be all zero).
        reward_features: ``phi[s, a, k]``, shape ``[S, A, K]``; the reward is ``phi @ theta``.
        initial: ``p0[s]``, shape ``[S]``.
        discount: ``gamma`` in ``[0, 1]``.
        horizon: a positive int for a finite horizon ``H`` (trajectories of ``H`` pairs),
            or ``None`` for the infinite horizon (needs ``gamma < 1``).
        obs_features: optional binary ``psi[s, a, j]``, shape ``[S, A, M]`` (Section 4).
        allowed: optional boolean mask ``[S, A]`` of the actions available in each state
            (default: all).
        state_names, action_names, reward_feature_names, obs_feature_names: optional labels.

    Raises:
        MDPValidationError: naming the field, the index and the value of the first problem.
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
        low_precision = _low_precision(transitions) or _low_precision(initial)
        tol = PROB_TOL_LOW_PRECISION if low_precision else PROB_TOL
        T = as_tensor(transitions, "transitions")
        if T.dim() != 3:
            raise MDPValidationError("transitions", "expected 3 dimensions [S, A, S]",
                                     value=tuple(T.shape))
        S, A, S2 = T.shape
        if S != S2 or S == 0 or A == 0:
            raise MDPValidationError("transitions", "expected shape [S, A, S] with S, A > 0",
                                     value=tuple(T.shape))
        _check_finite(T, "transitions")

        if allowed is None:
            allowed_t = torch.ones(S, A, dtype=torch.bool)
        else:
            allowed_t = torch.as_tensor(np.asarray(allowed) if not torch.is_tensor(allowed)
                                        else allowed)
            _check_shape(allowed_t, "allowed", (S, A))
            if allowed_t.dtype != torch.bool:
                if not torch.all((allowed_t == 0) | (allowed_t == 1)):
                    raise MDPValidationError("allowed", "must be boolean (0/1)")
                allowed_t = allowed_t.to(torch.bool)
        no_action = ~allowed_t.any(dim=1)
        if no_action.any():
            s = int(no_action.nonzero()[0, 0])
            raise MDPValidationError("allowed", "every state needs at least one allowed action",
                                     s, allowed_t[s].tolist())

        # Transition rows: non-negative, sum to one for allowed actions.
        if T.is_sparse:
            vals = T.values()
            if (vals < 0).any():
                pos = int((vals < 0).nonzero()[0, 0])
                idx = tuple(int(i) for i in T.indices()[:, pos])
                raise MDPValidationError("transitions", "must be non-negative", idx,
                                         float(vals[pos]))
            row_sums = torch.sparse.sum(T, dim=2).to_dense()
        else:
            neg = T < 0
            if neg.any():
                idx = tuple(int(i) for i in neg.nonzero()[0])
                raise MDPValidationError("transitions", "must be non-negative", idx,
                                         float(T[idx]))
            row_sums = T.sum(dim=2)
        bad_rows = allowed_t & ((row_sums - 1).abs() > tol)
        if bad_rows.any():
            s, a = (int(i) for i in bad_rows.nonzero()[0])
            raise MDPValidationError("transitions", "row of an allowed action must sum to 1",
                                     (s, a), float(row_sums[s, a]))

        phi = as_tensor(reward_features, "reward_features")
        if phi.dim() != 3 or tuple(phi.shape[:2]) != (S, A):
            raise MDPValidationError("reward_features", f"expected shape [{S}, {A}, K]",
                                     value=tuple(phi.shape))
        _check_finite(phi, "reward_features")

        p0 = as_tensor(initial, "initial")
        _check_shape(p0, "initial", (S,))
        _check_finite(p0, "initial")
        if (p0 < 0).any():
            s = int((p0 < 0).nonzero()[0, 0])
            raise MDPValidationError("initial", "must be non-negative", s, float(p0[s]))
        if abs(float(p0.sum()) - 1) > tol:
            raise MDPValidationError("initial", "must sum to 1", value=float(p0.sum()))
        if low_precision:
            p0 = p0 / p0.sum()
            safe = torch.where(row_sums > 0, row_sums, torch.ones_like(row_sums))
            if T.is_sparse:
                i = T.indices()
                T = torch.sparse_coo_tensor(i, T.values() / safe[i[0], i[1]], T.shape).coalesce()
            else:
                T = T / safe[..., None]

        try:
            gamma = float(discount)
        except (TypeError, ValueError) as exc:
            raise MDPValidationError("discount", "must be a number", value=discount) from exc
        if not (0.0 <= gamma <= 1.0) or not np.isfinite(gamma):
            raise MDPValidationError("discount", "must lie in [0, 1]", value=discount)
        if horizon is not None:
            if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) \
                    or horizon <= 0:
                raise MDPValidationError("horizon", "must be a positive int or None",
                                         value=horizon)
            horizon = int(horizon)
        elif gamma >= 1.0:
            raise MDPValidationError("discount", "an infinite horizon (horizon=None) needs "
                                     "discount < 1", value=discount)

        psi = None
        if obs_features is not None:
            psi = as_tensor(obs_features, "obs_features")
            if psi.dim() != 3 or tuple(psi.shape[:2]) != (S, A):
                raise MDPValidationError("obs_features", f"expected shape [{S}, {A}, M]",
                                         value=tuple(psi.shape))
            nonbin = (psi != 0) & (psi != 1)
            if nonbin.any():
                idx = tuple(int(i) for i in nonbin.nonzero()[0])
                raise MDPValidationError("obs_features", "must be binary (0 or 1)", idx,
                                         float(psi[idx]))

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
        return torch.einsum("sak,...k->...sa", self.reward_features, theta)

    def check_theta(self, theta) -> torch.Tensor:
        theta = as_tensor(theta, "theta", self.dtype) if not torch.is_tensor(theta) else theta
        if theta.dtype != self.dtype:
            theta = theta.to(self.dtype)
        K = self.num_reward_features
        if theta.dim() not in (1, 2) or theta.shape[-1] != K:
            raise MDPValidationError("theta", f"expected shape [{K}] or [B, {K}]",
                                     value=tuple(theta.shape))
        if not torch.isfinite(theta).all():
            raise MDPValidationError("theta", "must be finite")
        return theta

    def with_horizon(self, horizon: int | None) -> TabularMDP:
        """The same MDP with another horizon (validated like the constructor's)."""
        return TabularMDP(
            self.transitions, self.reward_features, self.initial, self.discount,
            horizon=horizon, obs_features=self.obs_features, allowed=self.allowed,
            state_names=self.state_names, action_names=self.action_names,
            reward_feature_names=self.reward_feature_names,
            obs_feature_names=self.obs_feature_names)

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
                generator: torch.Generator | None = None, initial=None):
        """Sample ground-truth trajectories; see :func:`rollout`."""
        return rollout(self, policy, num_trajectories, length, generator, initial)


def _names(names, n: int, field: str, prefix: str) -> list[str]:
    if names is None:
        return [f"{prefix}{i}" for i in range(n)]
    names = [str(x) for x in names]
    if len(names) != n:
        raise MDPValidationError(field, f"expected {n} names", value=len(names))
    return names


# ---------------------------------------------------------------------- rollouts
def rollout(mdp: TabularMDP, policy: torch.Tensor, num_trajectories: int, length: int,
            generator: torch.Generator | None = None, initial=None):
    """Sample ``num_trajectories`` trajectories of ``length`` pairs under ``policy``.

    ``policy`` is ``[S, A]`` (stationary) or ``[H, S, A]`` (time-indexed, ``H >= length``).
    Vectorized over trajectories; deterministic for a seeded ``torch.Generator``.
    Returns a list of :class:`rimeo_ppl.data.Trajectory`.
    """
    from .data import Trajectory

    if num_trajectories <= 0 or length <= 0:
        raise MDPValidationError("num_trajectories/length", "must be positive",
                                 value=(num_trajectories, length))
    pol = torch.as_tensor(policy, dtype=mdp.dtype)
    S, A = mdp.num_states, mdp.num_actions
    if pol.dim() == 2:
        _check_shape(pol, "policy", (S, A))
    elif pol.dim() == 3:
        if pol.shape[1:] != (S, A) or pol.shape[0] < length:
            raise MDPValidationError("policy", f"expected [H>={length}, {S}, {A}]",
                                     value=tuple(pol.shape))
    else:
        raise MDPValidationError("policy", "expected [S, A] or [H, S, A]",
                                 value=tuple(pol.shape))
    p0 = mdp.initial if initial is None else as_tensor(initial, "initial")
    T = mdp.dense_transitions() if not mdp.is_sparse else None
    if T is None:
        # Sparse MDP: sample the next state from the selected CSR rows only, padded to the
        # largest row (never an [N, S] or [N, S, A] dense array).
        crow = mdp._T_csr.crow_indices()
        col = mdp._T_csr.col_indices()
        val = mdp._T_csr.values()
        width = max(int((crow[1:] - crow[:-1]).max()), 1)
        offs = torch.arange(width)
    N = num_trajectories
    states = torch.empty(N, length, dtype=torch.long)
    actions = torch.empty(N, length, dtype=torch.long)
    s = torch.multinomial(p0.expand(N, S), 1, generator=generator).squeeze(1)
    for t in range(length):
        pi_t = pol if pol.dim() == 2 else pol[t]
        a = torch.multinomial(pi_t[s], 1, generator=generator).squeeze(1)
        states[:, t], actions[:, t] = s, a
        if t + 1 < length:
            if T is not None:
                nxt = T[s, a]
                s = torch.multinomial(nxt, 1, generator=generator).squeeze(1)
            else:
                rows = s * A + a
                start, stop = crow[rows], crow[rows + 1]
                pos = start[:, None] + offs  # [N, width]
                inside = pos < stop[:, None]
                pos = torch.where(inside, pos, 0)
                probs = torch.where(inside, val[pos], 0.0)
                k = torch.multinomial(probs, 1, generator=generator).squeeze(1)
                s = col[pos[torch.arange(N), k]]
    return [Trajectory(states[i], actions[i]) for i in range(N)]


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
        return dict(zip(self.factor_names, self.states[i]))

    def state_index(self, **values) -> int:
        """The index of the state with the given factor values."""
        key = tuple(values[n] for n in self.factor_names)
        if key not in self.index:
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
    names = tuple(factors)
    if not names:
        raise MDPValidationError("factors", "need at least one factor")
    actions = list(actions)
    allowed = allowed or (lambda s, a: True)
    all_states = [dict(zip(names, vals)) for vals in itertools.product(*factors.values())]
    if valid is not None:
        all_states = [s for s in all_states if valid(s)]
    key = lambda s: tuple(s[n] for n in names)  # noqa: E731
    valid_keys = {key(s) for s in all_states}
    roots = [dict(s) for s in start] if start is not None else all_states
    for r in roots:
        if key(r) not in valid_keys:
            raise MDPValidationError("start", "not a valid state", value=r)

    # Breadth-first reachability under allowed actions.
    order: list[tuple] = []
    seen: set[tuple] = set()
    frontier = [key(r) for r in roots]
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
                for p, ns in dynamics(dict(st), a):
                    nk = key(ns)
                    if nk not in valid_keys:
                        raise MDPValidationError("dynamics", f"action {a!r} from {st} leads "
                                                 "to an invalid state", value=ns)
                    outs.append((float(p), nk))
                    if nk not in seen:
                        nxt_frontier.append(nk)
                succ[k][a] = outs
        frontier = nxt_frontier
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
            phi_rows.append(np.asarray(reward_features(st, a), dtype=float))
            if obs_features is not None:
                psi_rows.append(np.asarray(obs_features(st, a), dtype=float))
    phi = np.stack(phi_rows).reshape(S, A, -1)
    psi = np.stack(psi_rows).reshape(S, A, -1) if obs_features is not None else None
    if initial == "uniform":
        p0 = np.ones(S)
    elif initial == "start":
        p0 = np.zeros(S)
        for r in roots:
            p0[index[key(r)]] = 1.0
    elif callable(initial):
        p0 = np.array([float(initial(dict(zip(names, k)))) for k in order])
    else:
        raise MDPValidationError("initial", "expected 'uniform', 'start' or a function",
                                 value=initial)
    if p0.sum() <= 0:
        raise MDPValidationError("initial", "weights sum to zero")
    p0 = p0 / p0.sum()
    state_names = [",".join(f"{n}={v}" for n, v in zip(names, k)) for k in order]
    mdp = TabularMDP(T, phi, p0, discount, horizon, obs_features=psi, allowed=allow,
                     state_names=state_names, action_names=actions,
                     reward_feature_names=reward_feature_names,
                     obs_feature_names=obs_feature_names)
    return FactoredMDP(mdp, names, tuple(order), index)
