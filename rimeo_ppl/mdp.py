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
from collections.abc import Callable, Hashable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from .errors import MDPValidationError

DTYPE = torch.float64
#: Tolerance on the sums of probability vectors (transition rows, initial distribution,
#: policies): ``|sum - 1| <= PROB_TOL``; rows within it are renormalized.  1e-6 accepts
#: probabilities computed or stored in single precision (or printed with 7 digits) in
#: every dtype alike; inputs of half precision get ``4 * eps`` of their dtype.
PROB_TOL = 1e-6
#: Rows whose sum is within this of 1 are kept bit for bit (not renormalized), so that
#: exactly normalized inputs keep their fingerprint.
_RENORMALIZE_ABOVE = 1e-12
#: The largest finite horizon: planning materializes ``[H, S, A]`` tensors, so both ``H``
#: and ``H * S * A`` are capped (MAX_POLICY_ELEMENTS float64 values are 2 GiB).
MAX_HORIZON = 1_000_000
MAX_POLICY_ELEMENTS = 2**28

__all__ = [
    "DTYPE",
    "FactoredMDP",
    "MDPValidationError",
    "TabularMDP",
    "as_tensor",
    "check_horizon",
    "check_policy_values",
    "factored_mdp",
    "rollout",
]


def as_tensor(x: Any, field: str, dtype: torch.dtype = DTYPE) -> torch.Tensor:
    """Convert numpy arrays, lists or tensors to a CPU tensor of ``dtype`` (no copy if
    possible).

    Sparse COO tensors stay sparse (coalesced); CSR/CSC/BSR/BSC tensors become COO.
    Raises :class:`MDPValidationError` naming ``field`` for ragged, non-numeric (strings,
    ``None``, objects), complex or hybrid-sparse input.
    """
    if torch.is_tensor(x):
        if x.is_complex():
            raise MDPValidationError(field, "complex values are not supported",
                                     value=str(x.dtype))
        if x.layout != torch.strided:
            x = _sparse_coo(x, field)
            return x.to(dtype) if x.dtype != dtype else x
        if x.device.type != "cpu":
            x = x.cpu()
        return x.to(dtype)
    if _is_scipy_sparse(x):
        raise MDPValidationError(field, "scipy sparse matrices are not supported: pass a "
                                 "dense array or a torch sparse COO tensor",
                                 value=type(x).__name__)
    try:
        arr = np.asarray(x)
    except Exception as exc:
        raise MDPValidationError(field, f"ragged or non-numeric array ({exc})") from exc
    if arr.dtype.kind not in "biuf":
        raise MDPValidationError(field, "ragged or non-numeric array", value=str(arr.dtype))
    if arr.dtype.byteorder not in "=|":
        arr = arr.astype(arr.dtype.newbyteorder("="))
    if arr.dtype.kind == "u" and arr.dtype.itemsize == 8:
        arr = arr.astype(np.float64)  # torch has no uint64 conversion for every op
    return torch.as_tensor(arr).to(dtype)


def _is_scipy_sparse(x: Any) -> bool:
    return (type(x).__module__ or "").startswith("scipy.sparse")


def _sparse_coo(x: torch.Tensor, field: str) -> torch.Tensor:
    """A coalesced COO version of a sparse tensor of any layout (every dimension sparse)."""
    if x.layout != torch.sparse_coo:
        try:
            x = x.to_sparse_coo()
        except Exception as exc:
            raise MDPValidationError(field, f"cannot convert this sparse layout to COO "
                                     f"({exc})", value=str(x.layout)) from exc
    if x.sparse_dim() != x.dim():
        raise MDPValidationError(field, "hybrid sparse tensors (dense value dimensions) "
                                 "are not supported: every dimension must be sparse "
                                 "(e.g. t.to_dense().to_sparse())",
                                 value=(x.sparse_dim(), x.dim()))
    if x.device.type != "cpu":
        x = x.cpu()
    return x.coalesce()


def _dense(x: Any, field: str, dtype: torch.dtype = DTYPE) -> torch.Tensor:
    """``as_tensor`` made dense, detached and owned (a copy of the caller's data)."""
    t = as_tensor(x, field, dtype)
    if t.is_sparse:
        t = t.to_dense()
    return t.detach().clone().contiguous()


def _input_eps(x: Any) -> float:
    """Machine epsilon of the floating-point dtype of ``x`` (that of float64 otherwise)."""
    if torch.is_tensor(x):
        return float(torch.finfo(x.dtype).eps) if x.is_floating_point() else 2.0**-52
    dt = getattr(x, "dtype", None)
    if dt is not None and isinstance(dt, np.dtype) and dt.kind == "f":
        return float(np.finfo(dt).eps)
    return 2.0**-52


def _prob_tol(*inputs: Any) -> float:
    """``PROB_TOL``, or ``4 eps`` of the lowest-precision input if that is larger."""
    return max(PROB_TOL, 4 * max(_input_eps(x) for x in inputs))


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


def mdp_type_error(x: Any, field: str = "mdp") -> MDPValidationError:
    """The error for an ``mdp`` that is not a :class:`TabularMDP`, with a hint for what a
    user passes by mistake: a converted problem or a domain module (``.mdp()``), or the
    ``mdp`` method itself."""
    import inspect

    what = x.__name__ if inspect.ismodule(x) else type(x).__name__
    hint = ""
    if callable(getattr(x, "mdp", None)):
        hint = f"; a {'module' if inspect.ismodule(x) else type(x).__name__}'s MDP is its .mdp()"
    elif inspect.ismethod(x) and x.__name__ == "mdp":
        hint = "; call the method: .mdp()"
    return MDPValidationError(field, "expected a TabularMDP" + hint, value=what)


def _check_shape(t: torch.Tensor, field: str, shape: tuple) -> None:
    if tuple(t.shape) != tuple(shape):
        raise MDPValidationError(field, f"expected shape {tuple(shape)}", value=tuple(t.shape))


def _real_scalar(x: Any, field: str) -> float:
    """A real number (int, float, numpy or 0-d tensor scalar); not a bool or a string."""
    if isinstance(x, (bool, np.bool_)):
        raise MDPValidationError(field, "must be a number, not a bool", value=x)
    if torch.is_tensor(x) or isinstance(x, np.ndarray):
        if x.ndim != 0 or x.dtype in (torch.bool, np.bool_) or (
                torch.is_tensor(x) and x.is_complex()) or (
                isinstance(x, np.ndarray) and x.dtype.kind not in "iuf"):
            raise MDPValidationError(field, "must be a real number", value=x)
        return float(x)
    if not isinstance(x, (int, float, np.integer, np.floating)):
        raise MDPValidationError(field, "must be a number", value=x)
    return float(x)


def check_horizon(horizon: Any, field: str = "horizon", *, num_states: int = 1,
                  num_actions: int = 1) -> int:
    """A finite horizon: a positive int of at most ``MAX_HORIZON`` whose ``[H, S, A]``
    policy has at most ``MAX_POLICY_ELEMENTS`` entries; raises MDPValidationError."""
    if isinstance(horizon, (bool, np.bool_)) or not isinstance(horizon, (int, np.integer)) \
            or horizon <= 0:
        raise MDPValidationError(field, "must be a positive int or None", value=horizon)
    h = int(horizon)
    if h > MAX_HORIZON:
        raise MDPValidationError(field, f"at most {MAX_HORIZON:,} steps (finite-horizon "
                                 "planning is a loop over the steps)", value=horizon)
    if h * num_states * num_actions > MAX_POLICY_ELEMENTS:
        raise MDPValidationError(
            field, f"a [{h}, {num_states}, {num_actions}] policy would have more than "
            f"{MAX_POLICY_ELEMENTS:,} entries (2 GiB): use a shorter horizon or "
            "horizon=None", value=horizon)
    return h


def _bool_mask(x: Any, field: str, shape: tuple) -> torch.Tensor:
    """A boolean ``[S, A]`` mask from bools or 0/1 numbers (list, array or tensor)."""
    if torch.is_tensor(x):
        t = x.detach()
        if t.layout != torch.strided:
            t = _sparse_coo(t, field).to_dense()
        if t.is_complex():
            raise MDPValidationError(field, "must be boolean (0/1)", value=str(t.dtype))
        t = t.cpu()
    else:
        try:
            arr = np.asarray(x)
        except Exception as exc:
            raise MDPValidationError(field, f"ragged or non-numeric array ({exc})") from exc
        if arr.dtype.kind not in "biuf":
            raise MDPValidationError(field, "must be boolean (0/1): ragged or non-numeric "
                                     "array", value=str(arr.dtype))
        if arr.dtype.byteorder not in "=|":
            arr = arr.astype(arr.dtype.newbyteorder("="))
        if arr.dtype.kind == "u" and arr.dtype.itemsize == 8:
            arr = arr.astype(np.float64)
        t = torch.as_tensor(arr)
    _check_shape(t, field, shape)
    if t.dtype != torch.bool:
        nonbin = ~((t == 0) | (t == 1))
        if nonbin.any():
            idx = tuple(int(i) for i in nonbin.nonzero()[0])
            raise MDPValidationError(field, "must be boolean (0/1)", idx, t[idx].item())
        t = t != 0
    return t.clone().contiguous()


def _renormalize_rows(T: torch.Tensor, row_sums: torch.Tensor,
                      allowed: torch.Tensor) -> torch.Tensor:
    """Divide the rows of allowed actions whose sum is off by more than round-off by their
    sum (already checked to be within the tolerance); other rows are kept bit for bit."""
    fix = allowed & ((row_sums - 1).abs() > _RENORMALIZE_ABOVE)
    if not fix.any():
        return T
    div = torch.where(fix, row_sums, torch.ones_like(row_sums))
    if T.is_sparse:
        i = T.indices()
        return torch.sparse_coo_tensor(i, T.values() / div[i[0], i[1]], T.shape).coalesce()
    return T / div[..., None]


class TabularMDP:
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
        tol = _prob_tol(transitions, initial)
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
        _check_finite(T, "transitions")

        allowed_t = (torch.ones(S, A, dtype=torch.bool) if allowed is None
                     else _bool_mask(allowed, "allowed", (S, A)))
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
            row_sums = torch.sparse.sum(T, dim=2).to_dense() if T._nnz() else \
                torch.zeros(S, A, dtype=DTYPE)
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
        T = _renormalize_rows(T, row_sums, allowed_t)

        phi = _dense(reward_features, "reward_features")
        if phi.dim() != 3 or tuple(phi.shape[:2]) != (S, A):
            raise MDPValidationError("reward_features", f"expected shape [{S}, {A}, K]",
                                     value=tuple(phi.shape))
        if phi.shape[2] == 0:
            raise MDPValidationError("reward_features", "need at least one reward feature "
                                     "(K >= 1)", value=tuple(phi.shape))
        _check_finite(phi, "reward_features")

        p0 = _dense(initial, "initial")
        _check_shape(p0, "initial", (S,))
        _check_finite(p0, "initial")
        if (p0 < 0).any():
            s = int((p0 < 0).nonzero()[0, 0])
            raise MDPValidationError("initial", "must be non-negative", s, float(p0[s]))
        total = float(p0.sum())
        if abs(total - 1) > tol:
            raise MDPValidationError("initial", "must sum to 1", value=total)
        if abs(total - 1) > _RENORMALIZE_ABOVE:
            p0 = p0 / total

        try:
            gamma = _real_scalar(discount, "discount")
        except MDPValidationError as exc:
            raise MDPValidationError("discount", "must be a number in [0, 1]",
                                     value=discount) from exc
        if not (0.0 <= gamma <= 1.0) or not np.isfinite(gamma):
            raise MDPValidationError("discount", "must lie in [0, 1]", value=discount)
        if horizon is not None:
            horizon = check_horizon(horizon, num_states=S, num_actions=A)
        elif gamma >= 1.0:
            raise MDPValidationError("discount", "an infinite horizon (horizon=None) needs "
                                     "discount < 1", value=discount)

        psi = None
        if obs_features is not None:
            psi = _dense(obs_features, "obs_features")
            if psi.dim() != 3 or tuple(psi.shape[:2]) != (S, A):
                raise MDPValidationError("obs_features", f"expected shape [{S}, {A}, M]",
                                         value=tuple(psi.shape))
            if psi.shape[2] == 0:
                raise MDPValidationError("obs_features", "need at least one observation "
                                         "feature (M >= 1), or obs_features=None",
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
        if psi is None and obs_feature_names is not None:
            raise MDPValidationError("obs_feature_names", "given without obs_features",
                                     value=obs_feature_names)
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
        S = self.num_states
        if not torch.is_tensor(values) or values.dim() < 1 or values.shape[-1] != S:
            raise MDPValidationError("values", f"expected a tensor [..., {S}]",
                                     value=tuple(getattr(values, "shape", ())))
        if values.is_sparse:
            values = values.to_dense()
        if values.dtype != self.dtype:
            values = values.to(self.dtype)
        with torch.no_grad():
            if not bool(torch.isfinite(values).all()):
                raise MDPValidationError("values", "must be finite")
        return self._expected_next(values)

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
        S, A = self.num_states, self.num_actions
        if not torch.is_tensor(pair_mass) or pair_mass.dim() < 2 or \
                tuple(pair_mass.shape[-2:]) != (S, A):
            raise MDPValidationError("pair_mass", f"expected a tensor [..., {S}, {A}]",
                                     value=tuple(getattr(pair_mass, "shape", ())))
        if pair_mass.is_sparse:
            pair_mass = pair_mass.to_dense()
        if pair_mass.dtype != self.dtype:
            pair_mass = pair_mass.to(self.dtype)
        with torch.no_grad():
            if not bool(torch.isfinite(pair_mass).all()):
                raise MDPValidationError("pair_mass", "must be finite")
        return self._push_forward(pair_mass)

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
        with torch.no_grad():
            finite = bool(torch.isfinite(r).all())
        if not finite:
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
        with torch.no_grad():
            finite = bool(torch.isfinite(theta).all())
        if not finite:
            raise MDPValidationError("theta", "must be finite")
        return theta

    def with_horizon(self, horizon: int | None) -> TabularMDP:
        """The same MDP with another horizon (validated like the constructor's)."""
        return TabularMDP(
            self.transitions, self.reward_features, self.initial, self.discount,
            horizon=horizon, obs_features=self.obs_features, allowed=self.allowed,
            state_names=self.state_names, action_names=self.action_names,
            reward_feature_names=self.reward_feature_names,
            obs_feature_names=self.obs_feature_names if self.obs_features is not None
            else None)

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
        """Sample ground-truth trajectories; see :func:`rollout`."""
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


# ---------------------------------------------------------------------- rollouts
def check_policy_values(mdp: TabularMDP, policy: torch.Tensor, field: str = "policy",
                        tol: float | None = None) -> None:
    """Check the values of a policy ``[..., S, A]`` (shapes are the caller's business):
    finite, non-negative, exactly 0 on disallowed actions, and summing to 1 over the
    actions of every state within ``tol`` (default ``PROB_TOL``).  Raises an
    MDPValidationError naming the first bad entry."""
    tol = PROB_TOL if tol is None else tol
    with torch.no_grad():
        p = policy.detach()

        def first(mask):
            return tuple(int(i) for i in mask.nonzero()[0])

        bad = ~torch.isfinite(p)
        if bad.any():
            i = first(bad)
            raise MDPValidationError(field, "must be finite", i, float(p[i]))
        bad = p < 0
        if bad.any():
            i = first(bad)
            raise MDPValidationError(field, "probabilities must be non-negative", i, float(p[i]))
        bad = (p != 0) & ~mdp.allowed
        if bad.any():
            i = first(bad)
            raise MDPValidationError(field, "disallowed actions must have probability 0", i,
                                     float(p[i]))
        sums = p.sum(-1)
        bad = (sums - 1).abs() > tol
        if bad.any():
            i = first(bad)
            raise MDPValidationError(field, "must sum to 1 over the actions of each state",
                                     i, float(sums[i]))


def _positive_int(x: Any, field: str) -> int:
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, np.integer)) or x <= 0:
        raise MDPValidationError(field, "must be a positive int", value=x)
    return int(x)


#: The most steps ``rollout`` draws in one call (``num_trajectories * length``).
MAX_ROLLOUT_STEPS = 2**28


def rollout(mdp: TabularMDP, policy: torch.Tensor, num_trajectories: int, length: int,
            seed=None, initial=None):
    """Sample ``num_trajectories`` trajectories of ``length`` pairs under ``policy``.

    ``policy`` is ``[S, A]`` (stationary) or ``[H, S, A]`` (time-indexed, ``H >= length``),
    checked by :func:`check_policy_values`; ``initial`` (default ``mdp.initial``) a
    distribution ``[S]``.  ``seed``: ``int | torch.Generator | None`` (see
    :mod:`rimeo_ppl.seeding`; a generator is advanced).  Vectorized over trajectories;
    deterministic for a seed.
    Returns a list of :class:`rimeo_ppl.data.Trajectory`.
    """
    from .data import Trajectory
    from .seeding import as_generator

    if not isinstance(mdp, TabularMDP):
        raise mdp_type_error(mdp)
    N = _positive_int(num_trajectories, "num_trajectories")
    length = _positive_int(length, "length")
    if N * length > MAX_ROLLOUT_STEPS:
        raise MDPValidationError("num_trajectories", f"num_trajectories * length must be at "
                                 f"most {MAX_ROLLOUT_STEPS:,}", value=(N, length))
    generator = as_generator(seed)
    tol = _prob_tol(policy) if torch.is_tensor(policy) or isinstance(policy, np.ndarray) \
        else PROB_TOL
    pol = _dense(policy, "policy", mdp.dtype)
    S, A = mdp.num_states, mdp.num_actions
    if pol.dim() == 2:
        _check_shape(pol, "policy", (S, A))
    elif pol.dim() == 3:
        if pol.shape[1:] != (S, A) or pol.shape[0] < length:
            raise MDPValidationError("policy", f"expected [H>={length}, {S}, {A}]",
                                     value=tuple(pol.shape))
        pol = pol[:length]
    else:
        raise MDPValidationError("policy", "expected [S, A] or [H, S, A]",
                                 value=tuple(pol.shape))
    check_policy_values(mdp, pol, "policy", tol)
    if initial is None:
        p0 = mdp.initial
    else:
        p0 = _dense(initial, "initial", mdp.dtype)
        _check_shape(p0, "initial", (S,))
        _check_finite(p0, "initial")
        if (p0 < 0).any():
            s = int((p0 < 0).nonzero()[0, 0])
            raise MDPValidationError("initial", "must be non-negative", s, float(p0[s]))
        if abs(float(p0.sum()) - 1) > _prob_tol(initial):
            raise MDPValidationError("initial", "must sum to 1", value=float(p0.sum()))
    T = mdp.dense_transitions() if not mdp.is_sparse else None
    if T is None:
        # Sparse MDP: sample the next state from the selected CSR rows only, padded to the
        # largest row (never an [N, S] or [N, S, A] dense array).
        crow = mdp._T_csr.crow_indices()
        col = mdp._T_csr.col_indices()
        val = mdp._T_csr.values()
        width = max(int((crow[1:] - crow[:-1]).max()), 1)
        offs = torch.arange(width)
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
                for p, ns in _outcomes(dynamics, st, a, names):
                    nk = key(ns)
                    if nk not in valid_keys:
                        raise MDPValidationError("dynamics", f"action {a!r} from {st} leads "
                                                 "to an invalid state", value=ns)
                    outs.append((_real_scalar(p, "dynamics"), nk))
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
            phi_rows.append(_feature_row(reward_features, st, a, "reward_features"))
            if obs_features is not None:
                psi_rows.append(_feature_row(obs_features, st, a, "obs_features"))
    phi = _stack_rows(phi_rows, "reward_features").reshape(S, A, -1)
    psi = (_stack_rows(psi_rows, "obs_features").reshape(S, A, -1)
           if obs_features is not None else None)
    if initial == "uniform":
        p0 = np.ones(S)
    elif initial == "start":
        p0 = np.zeros(S)
        for r in roots:
            p0[index[key(r)]] = 1.0
    elif callable(initial):
        p0 = np.array([_real_scalar(initial(dict(zip(names, k))), "initial") for k in order])
        if not np.all(np.isfinite(p0)) or (p0 < 0).any():
            raise MDPValidationError("initial", "weights must be finite and non-negative",
                                     value=p0[~np.isfinite(p0) | (p0 < 0)][0])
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
