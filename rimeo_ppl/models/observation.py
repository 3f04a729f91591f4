"""Observation models ``P(<s,a>_o | <s,a>_g)`` over the valid state-action pairs (Eq. 2).

Every model answers the question inference asks, one observed step at a time:

* ``log_prob(mdp, observed, confidence=None)`` -> ``[..., P]``: ``log P(o | g)`` of each
  observed pair index ``o`` (shape ``[...]``) under every ground truth ``g`` (``-inf``
  where impossible).  This is what the forward-backward multiplies in, and it costs
  ``O(P M)`` per step for :class:`FeatureNoise`: no ``[P, P]`` object is built.
* ``sample(mdp, ground_truth, seed)`` -> observed pair indices (generative models).
* ``log_matrix(mdp)`` -> the dense ``[P, P]`` matrix (rows ``g``, columns ``o``), for small
  MDPs only: Pyro's ``DiscreteHMM`` and the enumerated program need it.

:class:`FeatureNoise` is the paper's feature-factored model (Eq. 6), normalized over the
valid observations (default, generative) or the raw kernel; :class:`ConfidenceEvidence`
adds the confidence score as a noisy reading of the kernel (``docs/DESIGN.md``, departure
4).  How the parameters are fitted lives in :mod:`rimeo_ppl.inference`.
"""

from __future__ import annotations

import math
import weakref
from abc import ABC, abstractmethod

import torch

from ..mdp import DTYPE, MDPValidationError, TabularMDP, as_tensor
from ..seeding import Seed, as_generator

__all__ = [
    "ConfidenceEvidence",
    "FeatureNoise",
    "KnownObservation",
    "ObservationModel",
    "Perfect",
    "feature_agreement",
    "kernel_log_rows",
    "log_normalizer",
    "pair_obs_features",
]

#: A finite stand-in for ``log 0`` inside the normalizer's sums (``exp`` of it is exactly 0,
#: and unlike ``-inf`` it keeps gradients finite).
_LOG_ZERO = -1e30
#: Work budget (multiply-adds) of one block of the direct normalizer sum.
_BLOCK = 2**24
#: The axis-by-axis normalizer is used when ``M 2^M`` is below this and below the direct cost.
_MAX_CUBE = 2**27


class ObservationModel(ABC):
    """Interface: ``log P(o | g)`` over valid pairs, per observed step."""

    @abstractmethod
    def log_prob(self, mdp: TabularMDP, observed: torch.Tensor,
                 confidence: torch.Tensor | None = None) -> torch.Tensor:
        """``[..., P]`` ``log P(o | g)`` for observed pair indices ``[...]``, every ``g``."""

    def log_matrix(self, mdp: TabularMDP) -> torch.Tensor:
        """Dense ``[P, P]`` ``log P(o | g)``, rows ``g`` (``O(P^2)``: small MDPs only)."""
        pairs = torch.arange(mdp.num_pairs, device=mdp.valid_pairs.device)
        return self.log_prob(mdp, pairs).transpose(-1, -2)

    def sample(self, mdp: TabularMDP, ground_truth: torch.Tensor, seed: Seed = None
               ) -> torch.Tensor:
        """Observed pair indices drawn from ``P(o | g)`` for ground-truth indices ``[n]``."""
        if not self.generative:
            raise MDPValidationError("obs_model", "an unnormalized kernel cannot generate "
                                     "observations")
        return _draw(self.log_matrix(mdp)[_check_observed(mdp, ground_truth)], seed)

    def parameters(self) -> dict[str, torch.Tensor]:
        return {}

    @property
    def generative(self) -> bool:
        """Whether ``P(. | g)`` sums to one over the valid observations."""
        return True


def _draw(log_rows: torch.Tensor, seed: Seed) -> torch.Tensor:
    """One inverse-CDF draw per row of log-probabilities ``[n, P]``; zero entries never."""
    top = log_rows.amax(-1, keepdim=True)
    if torch.isneginf(top).any():
        g = int(torch.isneginf(top).nonzero()[0, 0])
        raise MDPValidationError("reliability", "no valid observation has positive "
                                 "probability for this ground truth", g)
    probs = torch.exp(log_rows - top)
    cdf = probs.cumsum(-1)
    total = cdf[:, -1:].contiguous()
    u = torch.rand(cdf.shape[0], 1, generator=as_generator(seed), dtype=cdf.dtype)
    idx = torch.searchsorted(cdf, u * total, right=True).squeeze(-1)
    last = torch.searchsorted(cdf, total, right=False).squeeze(-1)  # last positive entry
    return torch.minimum(idx, last)


def _needs_graph(*tensors: torch.Tensor) -> bool:
    """Whether autograd records operations on ``tensors`` (else in-place ops are fine)."""
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


def pair_obs_features(mdp: TabularMDP, obs_features=None) -> torch.Tensor:
    """Observation features over the valid pairs, ``[P, M]`` (``obs_features`` ``[S, A, M]``
    or ``[P, M]``; default ``mdp.obs_features``)."""
    psi = mdp.obs_features if obs_features is None else as_tensor(obs_features,
                                                                  "obs_features")
    if psi is None:
        raise MDPValidationError("obs_features", "the MDP has no observation features; pass "
                                 "obs_features to the observation model")
    if psi.dim() == 3:
        if psi.shape[:2] != (mdp.num_states, mdp.num_actions):
            raise MDPValidationError("obs_features", f"expected [{mdp.num_states}, "
                                     f"{mdp.num_actions}, M]", value=tuple(psi.shape))
        psi = psi[mdp.valid_pairs[:, 0], mdp.valid_pairs[:, 1]]
    elif psi.dim() != 2 or psi.shape[0] != mdp.num_pairs:
        raise MDPValidationError("obs_features", f"expected [S, A, M] or [P={mdp.num_pairs}, M]",
                                 value=tuple(psi.shape))
    return psi.to(DTYPE)


def feature_agreement(psi_o: torch.Tensor, psi_g: torch.Tensor) -> torch.Tensor:
    """``a_j(o, g) = 1[psi_j(o) = psi_j(g)]`` (Section 4) for aligned rows ``[..., M]``."""
    return psi_o == psi_g


def _log_factors(reliability: torch.Tensor):
    """``(log p, log(1 - p))`` with ``0 log 0 = 0``, and masks of ``p = 1``, ``p = 0``."""
    p = reliability
    one, zero = p >= 1.0, p <= 0.0
    log_p = torch.where(zero, torch.zeros_like(p), torch.log(torch.where(zero, 0.5, p)))
    log_q = torch.where(one, torch.zeros_like(p), torch.log1p(-torch.where(one, 0.5, p)))
    return log_p, log_q, one.to(p.dtype), zero.to(p.dtype)


def _agreement_sum(psi: torch.Tensor, psi_o: torch.Tensor, on_agree: torch.Tensor,
                   on_disagree: torch.Tensor) -> torch.Tensor:
    """``sum_j [a_j] x_j + [not a_j] y_j`` for every row of ``psi [P, M]`` against each
    ``psi_o [..., M]``: ``[B..., ..., P]`` (``x, y`` ``[B..., M]``).

    With ``a_j = 1 - psi_j(o) - psi_j(g) + 2 psi_j(o) psi_j(g)`` the sum is affine in
    ``psi(g)``: one ``[P, M] @ [M, n]`` product, ``O(P M)`` per observed step.
    """
    e = on_agree - on_disagree  # [B.., M]
    batch = e.shape[:-1]
    lead = psi_o.shape[:-1]
    ones = (1,) * len(lead)
    e_ = e.reshape(tuple(batch) + ones + (e.shape[-1],))
    const = on_disagree.sum(-1).reshape(tuple(batch) + ones) + (e_ * (1 - psi_o)).sum(-1)
    slope = e_ * (2 * psi_o - 1)  # [B.., ..., M]
    return const.unsqueeze(-1) + slope @ psi.t()


def kernel_log_rows(psi: torch.Tensor, psi_o: torch.Tensor, reliability: torch.Tensor
                    ) -> torch.Tensor:
    """The raw Eq. 6 kernel ``log k(o, g) = sum_j [a_j] log p_j + [not a_j] log(1 - p_j)``
    of each observation row ``psi_o [..., M]`` against every ``g`` (``psi [P, M]``):
    ``[B..., ..., P]`` for ``reliability [B..., M]``.  ``O(P M)`` per row; exact ``-inf``
    where a feature with ``p_j = 1`` disagrees or one with ``p_j = 0`` agrees, with finite
    gradients elsewhere.  The kernel is symmetric in ``(o, g)``."""
    log_p, log_q, one, zero = _log_factors(reliability)
    out = _agreement_sum(psi, psi_o, log_p, log_q)
    if bool(one.any()) or bool(zero.any()):
        impossible = _agreement_sum(psi, psi_o, zero, one)
        out = out.masked_fill(impossible > 0.5, float("-inf"))
    return out


_GROUPS: dict[int, tuple] = {}


def _distinct_vectors(psi: torch.Tensor):
    """``(unique rows [U, M], inverse [P], counts [U])`` of ``psi``, cached per tensor (the
    same ``psi`` serves every session of a learner)."""
    hit = _GROUPS.get(id(psi))
    if hit is not None and hit[0]() is psi and hit[1] == psi._version:
        return hit[2]
    out = torch.unique(psi, dim=0, return_inverse=True, return_counts=True)
    if len(_GROUPS) > 64:
        _GROUPS.clear()
    _GROUPS[id(psi)] = (weakref.ref(psi), psi._version, out)
    return out


def log_normalizer(psi: torch.Tensor, reliability: torch.Tensor) -> torch.Tensor:
    """``log Z(g) = log sum_{o valid} k(o, g)`` of the normalized Eq. 6 model, ``[B..., P]``.

    Exact, without enumerating pairs x pairs.  ``Z`` depends on ``g`` only through its
    feature vector, so the valid pairs are grouped into their ``U`` distinct vectors with
    counts ``c(u)``, and ``Z(u) = sum_{u'} c(u') k(u', u)`` is computed by whichever of two
    exact methods costs less:

    * axis by axis: ``c`` as a tensor on ``{0, 1}^M`` and the 2x2 kernel of each feature
      applied along its axis: ``O(M 2^M)`` (small ``M``);
    * directly over the distinct vectors, in blocks: ``O(U^2 M)`` time, ``O(U M + block)``
      memory (features with many distinct vectors, e.g. an identity code).
    """
    uniq, inverse, counts = _distinct_vectors(psi)
    U, M = uniq.shape
    log_c = torch.log(counts.to(psi.dtype))
    # (per unit of work the direct sum, a matrix product, runs ~8x faster: measured)
    if M * 2**M <= _MAX_CUBE and 8 * M * 2**M <= U * U * M:
        logz = _normalizer_by_axes(uniq, log_c, reliability)
    else:
        logz = _normalizer_direct(uniq, log_c, reliability)
    return logz[..., inverse]


def _normalizer_by_axes(uniq, log_c, reliability):
    """Axis by axis in probability space (2x2 products: cheap, and cheap to differentiate);
    in log space if a value nears the underflow limit (reliabilities within ~1e-12 of 0
    or 1 on many features)."""
    M = uniq.shape[1]
    batch = reliability.shape[:-1]
    bits = 2 ** torch.arange(M - 1, -1, -1, device=uniq.device)
    cell = (uniq.long() * bits).sum(-1)  # row-major index of each vector in {0,1}^M
    p = reliability
    x = log_c.new_zeros(2**M).index_put((cell,), log_c.exp()).expand(*batch, 2**M)
    for j in range(M):  # apply [[p, 1-p], [1-p, p]] along axis j
        x = x.reshape(*batch, 2**j, 2, 2 ** (M - j - 1))
        a, b = p[..., j, None, None], 1.0 - p[..., j, None, None]
        x0, x1 = x[..., 0, :], x[..., 1, :]
        x = torch.stack([a * x0 + b * x1, b * x0 + a * x1], -2)
    z = x.reshape(*batch, 2**M)[..., cell]
    if bool((z.detach() < 1e-250).any()):
        return _log_normalizer_by_axes(cell, log_c, reliability)
    return z.log()


def _log_normalizer_by_axes(cell, log_c, reliability):
    M = reliability.shape[-1]
    batch = reliability.shape[:-1]
    cube = log_c.new_full((2**M,), _LOG_ZERO).index_put((cell,), log_c)
    x = cube.expand(*batch, 2**M)
    log_p, log_q, one, zero = _log_factors(reliability)
    lp = torch.where(zero > 0, _LOG_ZERO, log_p.clamp_min(_LOG_ZERO))
    lq = torch.where(one > 0, _LOG_ZERO, log_q.clamp_min(_LOG_ZERO))
    for j in range(M):
        x = x.reshape(*batch, 2**j, 2, 2 ** (M - j - 1))
        a, b = lp[..., j, None, None], lq[..., j, None, None]
        x0, x1 = x[..., 0, :], x[..., 1, :]
        x = torch.stack([torch.logaddexp(a + x0, b + x1), torch.logaddexp(b + x0, a + x1)], -2)
    return x.reshape(*batch, 2**M)[..., cell]


def _normalizer_direct(uniq, log_c, reliability):
    U, M = uniq.shape
    rows = max(1, _BLOCK // max(U * M, 1))
    parts = []
    for start in range(0, U, rows):
        logk = kernel_log_rows(uniq, uniq[start:start + rows], reliability)  # [B.., r, U]
        parts.append(torch.logsumexp(logk.clamp_min(_LOG_ZERO) + log_c, -1))
    return torch.cat(parts, -1)


def _check_reliability(reliability, M: int) -> torch.Tensor:
    p = reliability if torch.is_tensor(reliability) and reliability.dtype == DTYPE \
        else as_tensor(reliability, "reliability")
    if p.shape[-1:] != (M,):
        raise MDPValidationError("reliability", f"expected trailing dimension {M}",
                                 value=tuple(p.shape))
    bad = ~torch.isfinite(p.detach()) | (p.detach() < 0) | (p.detach() > 1)
    if bad.any():
        j = tuple(int(i) for i in bad.nonzero()[0])
        raise MDPValidationError("reliability", "must lie in [0, 1]", j, float(p[j]))
    return p


def _distinct_observed(mdp: TabularMDP, observed):
    """``(distinct observed pair indices [U], inverse [...])``: a model's rows are
    computed once per distinct observed pair."""
    return torch.unique(_check_observed(mdp, observed), return_inverse=True)


def _gather_rows(rows: torch.Tensor, inverse: torch.Tensor) -> torch.Tensor:
    """``rows [B.., U, P]`` read at ``inverse [...]``: ``[B.., ..., P]``."""
    out = rows.index_select(-2, inverse.reshape(-1))
    return out.reshape(*rows.shape[:-2], *inverse.shape, rows.shape[-1])


def _check_observed(mdp: TabularMDP, observed) -> torch.Tensor:
    o = torch.as_tensor(observed)
    if o.dtype not in (torch.int64, torch.int32, torch.int16, torch.int8, torch.uint8):
        raise MDPValidationError("observed", "expected integer pair indices",
                                 value=str(o.dtype))
    if o.numel() and (int(o.min()) < 0 or int(o.max()) >= mdp.num_pairs):
        raise MDPValidationError("observed", f"pair indices must lie in [0, {mdp.num_pairs})")
    return o.long()


class FeatureNoise(ObservationModel):
    """The feature-factored observation model of Eq. 6.

    Args:
        obs_features: binary ``psi`` as ``[S, A, M]`` or ``[P, M]`` over valid pairs
            (``None``: the MDP's ``obs_features``).
        reliability: ``p_j = P(psi_j)``, the probability that feature ``j`` is perceived
            correctly, ``[M]`` (or batched ``[B, M]``) in ``[0, 1]``; differentiable.
        normalized: ``True`` (default): the likelihood ``k(o, g) / Z(g)``, normalized over
            the valid observations (generative; what the authors' code does).  ``False``:
            the raw kernel ``k(o, g)``, an unnormalized likelihood.
    """

    def __init__(self, obs_features=None, reliability=None, normalized: bool = True):
        self.obs_features = None if obs_features is None else as_tensor(obs_features,
                                                                         "obs_features")
        if reliability is None:
            raise MDPValidationError("reliability", "is required")
        M = None if self.obs_features is None else self.obs_features.shape[-1]
        self.reliability = (_check_reliability(reliability, M) if M is not None
                            else as_tensor(reliability, "reliability"))
        self.normalized = bool(normalized)
        self._cache: dict[str, tuple] = {}

    def with_reliability(self, reliability) -> FeatureNoise:
        return FeatureNoise(self.obs_features, reliability, self.normalized)

    def _memo(self, key: str, mdp: TabularMDP, make):
        hit = self._cache.get(key)
        if hit is None or hit[0]() is not mdp:
            hit = (weakref.ref(mdp), make())
            self._cache[key] = hit
        return hit[1]

    def features(self, mdp: TabularMDP) -> torch.Tensor:
        """``psi`` over the valid pairs, ``[P, M]`` (computed once per MDP)."""
        return self._memo("psi", mdp, lambda: pair_obs_features(mdp, self.obs_features))

    def log_kernel(self, mdp: TabularMDP, observed) -> torch.Tensor:
        """Raw Eq. 6 ``log k(o, g)`` for observed indices ``[...]``: ``[B.., ..., P]``."""
        psi = self.features(mdp)
        p = _check_reliability(self.reliability, psi.shape[-1])
        return kernel_log_rows(psi, psi[_check_observed(mdp, observed)], p)

    def log_normalizer(self, mdp: TabularMDP) -> torch.Tensor:
        """``log Z(g)`` ``[B.., P]`` (:func:`log_normalizer`; once per MDP)."""
        psi = self.features(mdp)

        def make():
            return log_normalizer(psi, _check_reliability(self.reliability, psi.shape[-1]))

        # (not kept when it carries an autograd graph: a backward pass frees it)
        return make() if self.reliability.requires_grad else self._memo("logz", mdp, make)

    def log_prob(self, mdp, observed, confidence=None):
        uniq, inverse = _distinct_observed(mdp, observed)
        return _gather_rows(self.normalize(mdp, self.log_kernel(mdp, uniq)), inverse)

    def normalize(self, mdp: TabularMDP, logk: torch.Tensor, *, inplace: bool = False
                  ) -> torch.Tensor:
        """``log P(o | g)`` from ``log k(o, g)`` ``[B.., ..., P]`` (the raw kernel as is;
        ``inplace``: into ``logk``)."""
        if not self.normalized:
            return logk
        logz = self.log_normalizer(mdp)
        lead = logk.dim() - logz.dim()
        logz = logz.reshape(tuple(logz.shape[:-1]) + (1,) * lead + (logz.shape[-1],))
        return logk.sub_(logz) if inplace and logk.shape == torch.broadcast_shapes(
            logk.shape, logz.shape) else logk - logz

    def sample(self, mdp, ground_truth, seed=None):
        # k is symmetric, so the row P(. | g) over o is log k(g, .) - log Z(g).
        if not self.normalized:
            return super().sample(mdp, ground_truth, seed)
        g = _check_observed(mdp, ground_truth)
        rows = self.log_kernel(mdp, g)
        if rows.dim() != 2:
            raise MDPValidationError("reliability", "sampling needs one reliability vector")
        return _draw(rows, seed)

    def parameters(self) -> dict[str, torch.Tensor]:
        return {"reliability": self.reliability}

    @property
    def generative(self) -> bool:
        return self.normalized

    def __repr__(self) -> str:
        p = [round(float(x), 4) for x in self.reliability.detach().reshape(-1)[:8]]
        return f"FeatureNoise(reliability={p}, normalized={self.normalized})"


class ConfidenceEvidence(ObservationModel):
    """A :class:`FeatureNoise` model whose confidence scores are evidence too.

    The observation of a step is ``(o_t, c_t)``: ``o_t`` from the base model and, given
    ``(o_t, g)``, ``log c_t ~ Normal(log k(o_t, g; P*), scale^2)`` -- the score is a noisy
    reading of the Eq. 6 kernel (Fig. 2: scores "measure possible match with the unknown
    ground truth").  A missing score (NaN) contributes nothing.  ``docs/DESIGN.md``,
    departure 4.
    """

    def __init__(self, base: FeatureNoise, scale: float):
        if not isinstance(base, FeatureNoise):
            raise MDPValidationError("base", "expected a FeatureNoise model",
                                     value=type(base).__name__)
        if not (isinstance(scale, int | float) and math.isfinite(scale) and scale > 0):
            raise MDPValidationError("scale", "must be a positive finite float", value=scale)
        self.base, self.scale = base, float(scale)

    def log_prob(self, mdp, observed, confidence=None):
        # The kernel and normalizer rows once per distinct observed pair, then per step
        # log P(o | g) + log N(log c; log k, s^2) = log k + k2 (log k - log c)^2 - log Z - k0.
        uniq, inverse = _distinct_observed(mdp, observed)
        logk_u = self.base.log_kernel(mdp, uniq)
        if confidence is None:
            return _gather_rows(self.base.normalize(mdp, logk_u), inverse)
        logk = _gather_rows(logk_u, inverse)
        logc = torch.as_tensor(confidence, dtype=logk.dtype).log()
        have = ~torch.isnan(logc)
        d = logk - logc.where(have, 0.0).unsqueeze(-1)
        out = torch.addcmul(logk, d, d, value=-0.5 / self.scale**2)
        const = math.log(self.scale * math.sqrt(2 * math.pi))
        if not bool(have.all()):  # a missing score contributes nothing
            out = torch.where(have.unsqueeze(-1), out - const, logk)
        elif _needs_graph(out):
            out = out - const
        else:
            out.sub_(const)
        return self.base.normalize(mdp, out, inplace=not _needs_graph(out))

    def sample(self, mdp, ground_truth, seed=None):
        return self.base.sample(mdp, ground_truth, seed)

    def parameters(self):
        return {**self.base.parameters(), "scale": torch.tensor(self.scale)}

    @property
    def generative(self) -> bool:
        return self.base.generative


class KnownObservation(ObservationModel):
    """A fully specified confusion matrix ``[P, P]`` (rows g, columns o), as in Robust IRL
    with a known observation model (Shahryari & Doshi 2017).  Rows must sum to one.
    Dense by nature: ``O(P)`` per step, ``O(P^2)`` memory."""

    def __init__(self, matrix):
        M = as_tensor(matrix, "matrix")
        if M.dim() != 2 or M.shape[0] != M.shape[1]:
            raise MDPValidationError("matrix", "expected a square [P, P] matrix",
                                     value=tuple(M.shape))
        bad = ~torch.isfinite(M) | (M < 0)
        if bad.any():
            idx = tuple(int(i) for i in bad.nonzero()[0])
            raise MDPValidationError("matrix", "entries must be finite and non-negative", idx,
                                     float(M[idx]))
        rows = M.sum(-1)
        off = (rows - 1).abs() > 1e-8
        if off.any():
            g = int(off.nonzero()[0, 0])
            raise MDPValidationError("matrix", "rows (ground truth) must sum to 1", g,
                                     float(rows[g]))
        self._log_columns = M.log().t().contiguous()  # [o, g]

    def _check(self, mdp: TabularMDP) -> None:
        if self._log_columns.shape[0] != mdp.num_pairs:
            raise MDPValidationError("matrix", f"expected [{mdp.num_pairs}, {mdp.num_pairs}] "
                                     "for this MDP's valid pairs",
                                     value=tuple(self._log_columns.shape))

    def log_prob(self, mdp, observed, confidence=None):
        self._check(mdp)
        return self._log_columns[_check_observed(mdp, observed)]

    def sample(self, mdp, ground_truth, seed=None):
        self._check(mdp)
        return _draw(self._log_columns.t()[_check_observed(mdp, ground_truth)], seed)

    def parameters(self) -> dict[str, torch.Tensor]:
        return {"matrix": self._log_columns.t().exp()}


class Perfect(ObservationModel):
    """Noise-free perception: the observation is the ground truth (plain IRL)."""

    def log_prob(self, mdp, observed, confidence=None):
        o = _check_observed(mdp, observed)
        out = torch.full((*o.shape, mdp.num_pairs), float("-inf"), dtype=DTYPE,
                         device=o.device)
        return out.scatter_(-1, o.unsqueeze(-1), 0.0)

    def sample(self, mdp, ground_truth, seed=None):
        return _check_observed(mdp, ground_truth).clone()
