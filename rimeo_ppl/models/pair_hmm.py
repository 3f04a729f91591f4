"""The pair-HMM: the one probabilistic representation shared by every consumer.

With a policy ``pi`` and dynamics ``T`` the ground truth ``g_t = (s_t, a_t)`` is a Markov
chain over the valid pairs (``mdp.valid_pairs``, ``P`` of them):

* initial:    ``P(g_0 = (s, a)) = p0(s) pi_0(a | s)``
* transition: ``P(g_{t+1} = (s', a') | g_t = (s, a)) = T(s' | s, a) pi_{t+1}(a' | s')``
* emission:   ``P(o_t | g_t)`` from an observation model (Eqs. 2-3).

The transition is kept factored, as the MDP's sparse ``T`` restricted to the valid pairs
(``[P, S]``, ``nnz(T)`` entries) and a per-pair policy factor, never as a ``[P, P]``
matrix: one step of the forward recursion is a sparse product and a pointwise factor.
Emissions are computed per observed step by the observation model (``O(P M)``).  The
dense ``[P, P]`` form (:meth:`PairHMM.dense`) exists for Pyro's ``DiscreteHMM`` and the
enumerated program, on small MDPs.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch

from ..data import ObservedBatch
from ..errors import MDPValidationError
from ..mdp import TabularMDP
from ..validate import as_tensor, check_mdp, check_policy_values, prob_tol, real_array
from .observation import ObservationModel

__all__ = ["PairHMM", "PairTransitions", "emission_log_probs", "pair_hmm"]

#: ``T`` restricted to the valid pairs is stored sparse (CSR) below this density.
SPARSE_MAX_DENSITY = 0.25


def _csr(rows: torch.Tensor, cols: torch.Tensor, vals: torch.Tensor, shape) -> torch.Tensor:
    order = torch.argsort(rows * shape[1] + cols)
    rows, cols, vals = rows[order], cols[order], vals[order]
    crow = torch.cat([rows.new_zeros(1), torch.cumsum(torch.bincount(rows, minlength=shape[0]),
                                                      0)])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "sparse CSR support is in beta"
        return torch.sparse_csr_tensor(crow, cols, vals, shape)


class PairTransitions:
    """``T(s' | s, a)`` over the valid pairs: a ``[P, S]`` operator (sparse when sparse).

    ``push(x)``: ``y(q) = sum_p x(p) T(s_q | p)`` for columns ``x [P, n]`` (the forward
    step without the policy factor); ``pull(y)``: ``x(p) = sum_q T(s_q | p) y(q)`` (the
    backward step).  Both cost ``O(nnz(T) n + P n)``.
    """

    def __init__(self, mdp: TabularMDP):
        A, S = mdp.num_actions, mdp.num_states
        self.pair_state = mdp.valid_pairs[:, 0]
        self.num_states = S
        P = mdp.num_pairs
        if mdp.is_sparse:
            flat = mdp._T_flat.coalesce()
            (r, s2), v = flat.indices(), flat.values()
            p = mdp.pair_index.reshape(-1)[r]
            keep = (p >= 0) & (v > 0)
            p, s2, v = p[keep], s2[keep], v[keep]
        else:
            dense = mdp._T_flat[self.pair_state * A + mdp.valid_pairs[:, 1]]  # [P, S]
            p, s2 = dense.nonzero(as_tuple=True)
            v = dense[p, s2]
        self.nnz = int(v.numel())
        self.sparse = self.nnz <= SPARSE_MAX_DENSITY * P * S
        self._log_entries: dict[str, tuple] = {}
        if self.sparse:
            self._T = _csr(p, s2, v, (P, S))  # pair -> next state
            self._Tt = _csr(s2, p, v, (S, P))  # next state -> predecessor pairs
        else:
            self._T = v.new_zeros(P, S).index_put_((p, s2), v)
            self._Tt = self._T.t().contiguous()

    def push(self, x: torch.Tensor) -> torch.Tensor:
        return (self._Tt @ x)[self.pair_state]

    def pull(self, y: torch.Tensor) -> torch.Tensor:
        z = y.new_zeros(self.num_states, y.shape[1]).index_add_(0, self.pair_state, y)
        return self._T @ z

    def push_log(self, x: torch.Tensor) -> torch.Tensor:
        """:meth:`push` in log space, exact however far apart the entries: a logsumexp
        per destination over ``T``'s entries, ``O(nnz(T) n)``."""
        dest, pred, log_v = self._entries("push")
        return _segment_logsumexp(x[pred] + log_v, dest, self.num_states)[self.pair_state]

    def pull_log(self, y: torch.Tensor) -> torch.Tensor:
        """:meth:`pull` in log space, ``O(nnz(T) n + P n)``."""
        z = _segment_logsumexp(y, self.pair_state, self.num_states)
        src, nxt, log_v = self._entries("pull")
        return _segment_logsumexp(z[nxt] + log_v, src, int(self.pair_state.numel()))

    def _entries(self, way: str):
        """``(segment, gathered index, log T [nnz, 1])`` of ``T``'s entries, grouped by
        destination state (``push``) or by source pair (``pull``); built once."""
        hit = self._log_entries.get(way)
        if hit is None:
            T = self._T.to_sparse_coo() if self.sparse else self._T.to_sparse()
            (p, s2), v = T.coalesce().indices(), T.coalesce().values()
            seg, idx = (s2, p) if way == "push" else (p, s2)
            order = torch.argsort(seg, stable=True)
            hit = (seg[order], idx[order], torch.log(v[order]).unsqueeze(1))
            self._log_entries[way] = hit
        return hit

    def predecessors(self):
        """CSR arrays of ``T^T`` (``crow [S + 1]``, pair ``col``, ``values``), for sampling."""
        if self.sparse:
            return self._Tt.crow_indices(), self._Tt.col_indices(), self._Tt.values()
        s2, p = self._Tt.nonzero(as_tuple=True)
        crow = torch.cat([s2.new_zeros(1), torch.cumsum(torch.bincount(
            s2, minlength=self.num_states), 0)])
        return crow, p, self._Tt[s2, p]

    def dense_log(self) -> torch.Tensor:
        """``log T(s_q | p)`` as a dense ``[P, P]`` (small MDPs only)."""
        T = self._T.to_dense() if self.sparse else self._T
        return torch.log(T[:, self.pair_state])


@dataclass(frozen=True, eq=False)
class PairHMM:
    """Initial distribution, factored transitions and emission model over the valid pairs.

    Attributes:
        log_initial: ``[P]`` ``log p0(s) + log pi_0(a | s)``.
        log_policy: ``[P]`` (stationary) or ``[H, P]`` (time-indexed) ``log pi_t(a | s)``,
            the factor of the pair entered at step ``t >= 1``.
        transitions: :class:`PairTransitions`.
        obs_model: the observation model (emissions).
        mdp: the MDP (valid pairs, features, discount).
    """

    log_initial: torch.Tensor
    log_policy: torch.Tensor
    transitions: PairTransitions
    obs_model: ObservationModel
    mdp: TabularMDP

    @property
    def num_pairs(self) -> int:
        return int(self.log_initial.shape[-1])

    @property
    def time_indexed(self) -> bool:
        return self.log_policy.dim() == 2

    @property
    def pairs(self) -> torch.Tensor:
        return self.mdp.valid_pairs

    @property
    def features(self) -> torch.Tensor:
        """``[P, K]`` reward features of the valid pairs."""
        return self.mdp.reward_features[self.pairs[:, 0], self.pairs[:, 1]]

    def dense(self, num_steps: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``(log_initial [P], log_transition [num_steps - 1, P, P])`` as dense tensors,
        for Pyro's ``DiscreteHMM`` and the enumerated program (``O(T P^2)``: small MDPs)."""
        log_T = self.transitions.dense_log()
        steps = range(1, num_steps)
        if self.time_indexed:
            lp = self.log_policy[1:num_steps]
        else:
            lp = self.log_policy.expand(len(steps), -1)
        return self.log_initial, log_T.unsqueeze(0) + lp.unsqueeze(1)


def pair_hmm(mdp: TabularMDP, policy: torch.Tensor, obs_model: ObservationModel) -> PairHMM:
    """The pair-HMM of ``(mdp, policy, obs_model)``; ``policy`` ``[S, A]`` or ``[H, S, A]``.

    The policy is checked (MDPValidationError naming the entry): finite, non-negative,
    exactly 0 on disallowed actions, rows summing to 1 within ``PROB_TOL``.
    ``O(nnz(T) + H P)``; differentiable in the policy and the observation model."""
    check_mdp(mdp)
    S, A = mdp.num_states, mdp.num_actions
    # a tensor keeps its float dtype (autograd); other input becomes float64
    pol = real_array(policy, "policy") if torch.is_tensor(policy) else as_tensor(
        policy, "policy", mdp.dtype)
    pol = pol.to_dense() if pol.is_sparse else pol
    if not pol.is_floating_point():
        pol = pol.to(mdp.dtype)
    if pol.shape[-2:] != (S, A) or pol.dim() not in (2, 3):
        raise MDPValidationError("policy", f"expected [{S}, {A}] or [H, {S}, {A}]",
                                 value=tuple(pol.shape))
    if not isinstance(obs_model, ObservationModel):
        raise MDPValidationError("obs_model", "expected an ObservationModel",
                                 value=type(obs_model).__name__)
    check_policy_values(mdp, pol, "policy", prob_tol(pol))
    ps, pa = mdp.valid_pairs[:, 0], mdp.valid_pairs[:, 1]
    pi_pairs = pol[..., ps, pa]  # [P] or [H, P]
    log_pi = _safe_log(pi_pairs)
    log_initial = _safe_log(mdp.initial[ps]) + (log_pi[0] if pol.dim() == 3 else log_pi)
    return PairHMM(log_initial, log_pi, _transitions(mdp), obs_model, mdp)


def _transitions(mdp: TabularMDP) -> PairTransitions:
    """Built once per MDP (the operator does not depend on the policy)."""
    ops = getattr(mdp, "_pair_transitions", None)
    if ops is None:
        ops = PairTransitions(mdp)
        mdp._pair_transitions = ops
    return ops


def _segment_logsumexp(x: torch.Tensor, seg: torch.Tensor, num: int) -> torch.Tensor:
    """``out[k] = log sum_{i: seg_i = k} exp(x_i)`` over rows ``x [E, n]`` (``-inf`` for an
    empty segment): each segment shifted by its own maximum."""
    idx = seg.unsqueeze(1).expand_as(x)
    top = x.new_full((num, x.shape[1]), float("-inf")).scatter_reduce(0, idx, x, "amax")
    top = torch.where(torch.isfinite(top), top, torch.zeros_like(top))
    total = x.new_zeros(num, x.shape[1]).index_add(0, seg, torch.exp(x - top[seg]))
    return _safe_log(total) + top


def _safe_log(x: torch.Tensor) -> torch.Tensor:
    """``log x`` with ``log 0 = -inf`` and zero (not NaN) gradients at 0."""
    pos = x > 0
    return torch.where(pos, torch.log(torch.where(pos, x, torch.ones_like(x))),
                       torch.full_like(x, float("-inf")))


def emission_log_probs(hmm: PairHMM, batch: ObservedBatch) -> torch.Tensor:
    """``log P(o_t^n (, c_t^n) | g_t = p)`` as ``[..., T, P, N]`` (0 on padded steps; leading
    dimensions for a batched observation model): the observation model at each observed
    step, ``O(T N P M)`` for Eq. 6."""
    obs = batch.pairs.t()  # [T, N]
    out = hmm.obs_model.log_prob(hmm.mdp, obs, batch.confidence.t())  # [..., T, N, P]
    if out.shape[-3:] != (*obs.shape, hmm.num_pairs):
        raise MDPValidationError("obs_model", f"log_prob must return [..., {hmm.num_pairs}]",
                                 value=tuple(out.shape))
    if not bool(batch.mask.all()):
        out = out.masked_fill(~batch.mask.t().unsqueeze(-1), 0.0)
    return out.transpose(-1, -2).contiguous()  # the recursions read [P, N] slices
