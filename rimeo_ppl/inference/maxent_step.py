"""The MaxEnt observation step (Eq. 8): the maximum-entropy feature reliabilities whose
Eq. 6 kernels match the confidence targets.

maximize ``sum_j H(p_j, pbar_j)`` subject to ``log k_c(p, pbar) = log O_c`` for every
constraint ``c`` (agreement pattern ``a_c``, target ``O_c``, weight ``w_c``: the number of
steps it stands for) and ``p_j + pbar_j = 1``, with ``k_c = prod_j p_j^{a_cj}
pbar_j^{1 - a_cj}``.  The constraints are written in log space (residuals are relative
errors, and the log-kernel is linear in ``(log p, log pbar)``).  Cost per evaluation:
``O(C M)`` for ``C`` constraints, ``M`` features; nothing depends on the number of pairs.

The solve (reasoning and alternatives in ``docs/DESIGN.md``):

1. *Feasibility*: ``p_LS = argmin_p sum_c w_c h_c(p)^2`` by Levenberg-Marquardt in logits.
   The constraints are *consistent* when ``max_c |h_c(p_LS)| <= constraint_tol``; if not,
   the targets are replaced by the closest achievable kernels ``k_c(p_LS)`` and the
   program picks the maximum-entropy ``p`` among the least-squares fits.
2. *Boundary*: a feature forced to exactly 0 or 1 by the constraints is set there (the
   entropy has infinite slope at the boundary, so no critical point of ``L`` exists).
3. *Maximum entropy* from ``p_LS`` with ``torch.optim.LBFGS`` (strong Wolfe):
   ``"lagrangian-gradient"`` (the paper's ``L'``: minimize ``||grad L||^2 / 2`` over
   ``(p, pbar)`` with the multipliers projected out in closed form), falling back to the
   augmented Lagrangian when ``L'`` stalls away from a critical point; or
   ``"augmented-lagrangian"`` directly.  A second-order test reports whether the answer
   is a local maximum; ``max_escapes`` restarts from a saddle along its direction of
   positive curvature.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..data import DataValidationError
from ..errors import MDPValidationError
from ..validate import DTYPE, as_tensor, positive_int, positive_number, probabilities

__all__ = [
    "OBJECTIVES",
    "ObservationConstraints",
    "ObservationStepResult",
    "bernoulli_entropy",
    "maxent_observation_step",
]

#: The solvers of :func:`maxent_observation_step`.
OBJECTIVES = ("lagrangian-gradient", "augmented-lagrangian")
#: Free features start from ``init`` clipped to ``[START_CLIP, 1 - START_CLIP]``.
START_CLIP = 1e-4
#: The least-squares phase keeps its logits in ``[-LS_LOGIT_CAP, LS_LOGIT_CAP]``.
LS_LOGIT_CAP = 40.0
#: A feature the least-squares fit puts within ``SNAP_TOL`` of 0 or 1 is a boundary candidate.
SNAP_TOL = 1e-6
#: ``pbar = (1 - p) e^d`` with ``|d| <= D_CAP`` (no overflow far from feasibility).
D_CAP = 30.0
#: Objective value standing in for a non-finite one during a line search.
NON_FINITE_VALUE = 1e100
#: Levenberg-Marquardt iteration cap of the L' polish.
POLISH_ITER = 20
#: L-BFGS iteration cap of one augmented-Lagrangian round (the next round goes on).
ALM_ROUND_ITER = 200
#: Step (in ``p``) off a saddle point along its direction of positive curvature.
ESCAPE_STEP = 0.05


@dataclass(frozen=True, eq=False)
class ObservationConstraints:
    """The constraints of the MaxEnt program (Eq. 8).

    Row ``c`` reads ``prod_{agreement[c, j]} p_j prod_{~agreement[c, j]} (1 - p_j) =
    target[c]`` and stands for ``weight[c]`` identical constraints.

    Attributes:
        agreement: ``[C, M]`` bool, the pattern ``psi^{o, g-hat}``.
        target: ``[C]`` in ``(0, 1]``, ``O-hat``.
        weight: ``[C]`` positive.
    """

    agreement: torch.Tensor
    target: torch.Tensor
    weight: torch.Tensor

    def __post_init__(self):
        a = torch.as_tensor(self.agreement)
        if a.dim() != 2 or a.shape[1] == 0:
            raise DataValidationError("constraints.agreement", "expected [C, M] with M > 0",
                                      value=tuple(a.shape))
        if a.dtype != torch.bool:
            if not torch.all((a == 0) | (a == 1)):
                raise DataValidationError("constraints.agreement", "must be boolean (0/1)")
            a = a.to(torch.bool)
        C = a.shape[0]
        t, w = as_tensor(self.target, "target"), as_tensor(self.weight, "weight")
        for name, x, ok in (("target", t, (t > 0) & (t <= 1)), ("weight", w, w > 0)):
            if x.shape != (C,):
                raise DataValidationError(f"constraints.{name}", f"expected [{C}]",
                                          value=tuple(x.shape))
            bad = ~(torch.isfinite(x) & ok)
            if bad.any():
                c = int(bad.nonzero()[0, 0])
                raise DataValidationError(f"constraints.{name}", "must be finite and "
                                          + ("in (0, 1]" if name == "target" else "positive"),
                                          c, float(x[c]))
        object.__setattr__(self, "agreement", a)
        object.__setattr__(self, "target", t)
        object.__setattr__(self, "weight", w)

    @classmethod
    def from_pairs(cls, psi: torch.Tensor, observed: torch.Tensor, ground_truth: torch.Tensor,
                   target: torch.Tensor, weight: torch.Tensor) -> ObservationConstraints:
        """One constraint per ``(o, g)`` combination: pattern ``psi(o) == psi(g)``
        (``psi [P, M]``), ``O(C M)``."""
        return cls(psi[observed] == psi[ground_truth], target, weight)

    @property
    def num_constraints(self) -> int:
        return int(self.agreement.shape[0])

    @property
    def num_features(self) -> int:
        return int(self.agreement.shape[1])

    def log_kernel(self, reliability) -> torch.Tensor:
        """``log k_c`` (Eq. 6) at ``reliability`` ``[M]``: ``[C]``."""
        p = probabilities(reliability, "reliability", (self.num_features,))
        a = self.agreement.to(DTYPE)
        one, zero = p >= 1, p <= 0
        log_p = torch.log(torch.where(zero, 1.0, p))  # 0 log 0 = 0 ...
        log_q = torch.log1p(-torch.where(one, 0.0, p))
        out = a @ log_p + (1 - a) @ log_q
        impossible = a @ zero.to(DTYPE) + (1 - a) @ one.to(DTYPE)  # ... unless it is used
        return out.masked_fill(impossible > 0, float("-inf"))

    def residuals(self, reliability) -> torch.Tensor:
        """``k_c - target_c`` at ``reliability``: ``[C]``."""
        return self.log_kernel(reliability).exp() - self.target


@dataclass(frozen=True, eq=False)
class ObservationStepResult:
    """Result of :func:`maxent_observation_step`.

    Attributes:
        reliability: ``[M]`` the MaxEnt ``P*(psi)`` in ``[0, 1]``.
        residuals: ``[C]`` ``k_c(reliability) - target_c`` against the original targets.
        max_residual: ``max_c |residuals_c|``.
        entropy: ``sum_j H(Bern(reliability_j))`` in nats.
        iterations: L-BFGS and Levenberg-Marquardt iterations, all phases together.
        converged: whether the solver met its tolerance.
        consistent: whether some ``p`` satisfies every constraint (to ``constraint_tol``).
        local_maximum: whether ``reliability`` passes the second-order test (the program
            is not convex; ``L'`` finds any critical point).
        message: what happened, in words.
    """

    reliability: torch.Tensor
    residuals: torch.Tensor
    max_residual: float
    entropy: float
    iterations: int
    converged: bool
    consistent: bool
    local_maximum: bool
    message: str


def bernoulli_entropy(p) -> torch.Tensor:
    """``H(Bern(p)) = -p log p - (1 - p) log(1 - p)`` elementwise (``0 log 0 = 0``)."""
    p = as_tensor(p, "p")
    return -(torch.xlogy(p, p) + torch.xlogy(1 - p, 1 - p))


def _logsigmoid(z: torch.Tensor) -> torch.Tensor:
    """``log sigmoid(z)`` as ``-softplus(-z)`` (torch's ``logsigmoid`` spins up threads even
    for a handful of values, which collapses on a loaded machine)."""
    return -F.softplus(-z)


class _Problem:
    """The Eq. 8 program over groups of features with identical agreement columns.

    Features that agree and disagree in exactly the same constraints are interchangeable:
    the program is solved over one variable per group (``n`` features each), which gives
    the symmetric solution the full program has when its maximum is unique (the usual
    case, e.g. all never-disagreeing features share the deficit of ``prod p = O-hat``),
    with fewer and better-conditioned variables.  Snapped groups enter as constants.
    """

    def __init__(self, agreement: torch.Tensor, weight: torch.Tensor, target: torch.Tensor,
                 n: torch.Tensor, free: torch.Tensor, values: torch.Tensor):
        a = agreement.to(DTYPE)
        self.A, self.D, self.n = a[:, free], 1.0 - a[:, free], n[free]
        self.An, self.Dn = self.A * self.n, self.D * self.n
        self.w, self.sw = weight, weight.sqrt()
        pf, nf = values[~free], n[~free]
        lp = torch.log(torch.where(pf > 0, pf, torch.ones_like(pf)))
        lq = torch.log1p(-torch.where(pf < 1, pf, torch.zeros_like(pf)))
        self.const = a[:, ~free] @ (nf * lp) + (1.0 - a[:, ~free]) @ (nf * lq)
        self.log_t = torch.log(target)

    @property
    def num_free(self) -> int:
        return int(self.A.shape[1])

    def log_k(self, logp, logq):
        return self.const + self.An @ logp + self.Dn @ logq

    def h(self, logp, logq):
        return self.log_k(logp, logq) - self.log_t

    def h_at(self, p):
        return self.h(torch.log(p), torch.log1p(-p))

    def residual_jac(self, z):
        """``sqrt(w) h`` at ``p = sigmoid(z)``, its Jacobian in ``z``, and ``h``."""
        p = torch.sigmoid(z)
        h = self.h(_logsigmoid(z), _logsigmoid(-z))
        return self.sw * h, self.sw[:, None] * (self.An * (1.0 - p) - self.Dn * p), h

    def parts(self, z, d):
        """``p = sigmoid(z)``, ``pbar = (1 - p) e^d`` (``d = 0``: ``p + pbar = 1``)."""
        logp, logq = _logsigmoid(z), _logsigmoid(-z) + d.clamp(-D_CAP, D_CAP)
        p, pbar = torch.sigmoid(z), logq.exp()
        ent = -(self.n * (p * logp + pbar * logq)).sum()
        return p, pbar, logp, logq, self.h(logp, logq), ent, p + pbar - 1.0

    def multipliers(self, z, d):
        """Least-squares ``(v, lambda)`` making ``grad_{p, pbar} L`` smallest at ``(z, d)``
        (per feature, each group counted ``n`` times)."""
        with torch.no_grad():
            p, pbar, logp, logq, _, _, _ = self.parts(z.detach(), d.detach())
            eye = torch.eye(p.shape[0], dtype=DTYPE)
            r = self.n.sqrt()[:, None]
            K = torch.cat([r * torch.cat([(self.A / p).t(), eye], 1),
                           r * torch.cat([(self.D / pbar).t(), eye], 1)], 0)
            rhs = torch.cat([r[:, 0] * (logp + 1.0), r[:, 0] * (logq + 1.0)])
            sol = torch.linalg.lstsq(K, rhs[:, None], driver="gelsd").solution[:, 0]
            return sol[:self.A.shape[0]], sol[self.A.shape[0]:]

    def lprime_residual_jac(self, x):
        """The residual ``r`` with ``||r||^2 / 2 = L'^2 / 2 = ||grad L||^2 / 2`` at ``x = (z,
        d)``, ``L = H + sum_c v_c h_c + sum_j lambda_j (p_j + pbar_j - 1)`` (Eq. 8), each
        group counted ``n`` times, with the multipliers at their least-squares optimum at
        ``x`` (variable projection; by the envelope theorem holding them constant gives the
        exact gradient); and its analytic Jacobian ``[R, 2G]``."""
        G = self.num_free
        z, d = x[:G], x[G:]
        v, lam = self.multipliers(z, d)
        p, pbar, logp, logq, h, _, s = self.parts(z, d)
        m = (d.abs() < D_CAP).to(DTYPE)  # d is clamped beyond D_CAP
        Av, Dv = self.A.t() @ v, self.D.t() @ v
        g_p = -(logp + 1.0) + Av / p + lam
        g_q = -(logq + 1.0) + Dv / pbar + lam
        rn = self.n.sqrt()
        r = torch.cat([rn * g_p, rn * g_q, rn * s, self.sw * h])
        zero = torch.zeros(G, dtype=DTYPE)
        blocks = [
            (-(1.0 - p) - Av * (1.0 - p) / p, zero),  # d g_p / d(z, d)
            (p + Dv * p / pbar, -m - Dv * m / pbar),  # d g_q
            (p * (1.0 - p) - p * pbar, pbar * m),  # d s
        ]
        rows = [torch.cat([torch.diag(rn * a), torch.diag(rn * b)], 1) for a, b in blocks]
        rows.append(torch.cat([self.sw[:, None] * (self.An * (1.0 - p) - self.Dn * p),
                               self.sw[:, None] * self.Dn * m], 1))
        return r, torch.cat(rows, 0)

    def lprime_value_grad(self, x):
        """``L'^2 / 2`` at ``x = (z, d)`` and its gradient ``J^T r`` (analytic)."""
        r, J = self.lprime_residual_jac(x)
        return 0.5 * float(r @ r), J.t() @ r

    def alm_value_grad(self, z, mu, rho):
        """The augmented Lagrangian ``-H + sum_c w_c (mu_c h_c + rho / 2 h_c^2)`` at
        ``pbar = 1 - p`` and its gradient in ``z`` (analytic)."""
        p = torch.sigmoid(z)
        logp, logq = _logsigmoid(z), _logsigmoid(-z)
        h = self.h(logp, logq)
        value = float((self.n * (p * logp + (1.0 - p) * logq)).sum()
                      + (self.w * (mu * h + 0.5 * rho * h * h)).sum())
        dh = self.An * (1.0 - p) - self.Dn * p  # [C, G]
        grad = self.n * (logp - logq) * p * (1.0 - p) + dh.t() @ (self.w * (mu + rho * h))
        return value, grad

    def first_order_multipliers(self, z):
        """Least-squares ``v`` of ``grad_p L = 0`` at ``p = sigmoid(z)``, ``pbar = 1 - p``."""
        with torch.no_grad():
            p = torch.sigmoid(z)
            J = self.An / p - self.Dn / (1.0 - p)  # d log k / d p   [C, G]
            grad_h = self.n * (torch.log1p(-p) - torch.log(p))
            return torch.linalg.lstsq(J.t(), -grad_h[:, None], driver="gelsd").solution[:, 0]


def _levenberg_marquardt(residual, x0: torch.Tensor, max_iter: int, stop):
    """Minimize ``||r(x)||^2 / 2`` by Levenberg-Marquardt with Marquardt's diagonal scaling
    (a variable running off to a boundary takes unit steps).  ``residual(x) -> (r, J)``;
    ``stop(x, r)`` ends it early.  Returns ``(x, iterations)``."""
    x = x0.clone()
    if x.numel() == 0:
        return x, 0
    r, J = residual(x)
    cost, mu, it = 0.5 * float(r @ r), 1e-3, 0
    eye = torch.eye(x.numel(), dtype=DTYPE)
    while it < max_iter and not stop(x, r):
        g, JTJ = J.t() @ r, J.t() @ J
        s = JTJ.diagonal().clamp_min(1e-300).rsqrt()
        Hs, gs = s[:, None] * JTJ * s[None, :], s * g
        if float(gs.abs().max()) <= 1e-13 * math.sqrt(2 * cost):
            break  # stationary (e.g. the least-squares fit of inconsistent constraints)
        it += 1
        while mu <= 1e12:
            x_new = x - s * torch.linalg.solve(Hs + mu * eye, gs)
            r_new, J_new = residual(x_new)
            cost_new = 0.5 * float(r_new @ r_new)
            if cost_new < cost:
                break
            mu *= 4.0
        else:
            break  # no decrease at any damping
        rel = (cost - cost_new) / cost
        x, r, J, cost = x_new, r_new, J_new, cost_new
        mu = max(mu / 3.0, 1e-12)
        if rel <= 1e-13:
            break
    return x, it


def _least_squares(prob: _Problem, z0: torch.Tensor, max_iter: int, stop_tol: float):
    """``argmin_z sum_c w_c h_c(sigmoid(z))^2`` (logits kept in ``[-LS_LOGIT_CAP,
    LS_LOGIT_CAP]``); ``(z, iterations)``."""
    def residual(z):
        r, J, _ = prob.residual_jac(z.clamp(-LS_LOGIT_CAP, LS_LOGIT_CAP))
        return r, J

    def stop(z, r):
        return float((r / prob.sw).abs().max()) <= stop_tol

    z, it = _levenberg_marquardt(residual, z0, max_iter, stop)
    return z.clamp(-LS_LOGIT_CAP, LS_LOGIT_CAP), it


def _forced_to_boundary(prob: _Problem, p: torch.Tensor, cand: torch.Tensor) -> bool:
    """Whether the candidates (at 1 agreeing everywhere, or at 0 disagreeing everywhere)
    must stay there: moving them inward lowers every ``log k_c`` alike, which the other
    features cannot make up for when ``1_C`` is outside the range of their Jacobian."""
    rest = ~cand
    if not rest.any():
        return True
    pr = p[rest]
    J = prob.sw[:, None] * (prob.An[:, rest] / pr - prob.Dn[:, rest] / (1.0 - pr))
    sol = torch.linalg.lstsq(J, prob.sw[:, None], driver="gelsd").solution
    resid = float(torch.linalg.vector_norm(J @ sol[:, 0] - prob.sw))
    return resid > 1e-6 * float(torch.linalg.vector_norm(prob.sw))


def _second_order(prob: _Problem, p: torch.Tensor, tol: float = 1e-6):
    """The reduced Hessian of ``H + sum_c v_c h_c`` on the tangent space of the constraints
    must be negative semi-definite; returns ``(ok, unit direction of largest curvature)``."""
    if p.numel() == 0:
        return True, p
    with torch.no_grad():
        p = p.clamp(1e-12, 1 - 1e-12)
        q = 1.0 - p
        J = prob.An / p - prob.Dn / q
        v = prob.first_order_multipliers(torch.logit(p))
        hess = -prob.n / (p * q) - (v[:, None] * (prob.An / p**2 + prob.Dn / q**2)).sum(0)
        _, sv, vh = torch.linalg.svd(J, full_matrices=True)
        rank = int((sv > 1e-10 * max(float(sv.max()), 1.0)).sum()) if sv.numel() else 0
        Z = vh[rank:].t()
        if Z.shape[1] == 0:
            return True, torch.zeros_like(p)
        red = Z.t() @ (hess[:, None] * Z)
        eig, vec = torch.linalg.eigh(0.5 * (red + red.t()))
        ok = bool(eig[-1] <= tol * max(1.0, float(hess.abs().max())))
        return ok, Z @ vec[:, -1]


def _lbfgs(fun, x0: torch.Tensor, max_iter: int, tol: float, stop=None, chunk: int = 10,
           rtol: float = 1e-12):
    """Minimize ``fun(x) -> (value, gradient)`` with torch's L-BFGS (strong Wolfe) in chunks
    of ``chunk`` iterations until ``stop(x)``, a gradient sup-norm ``<= tol``, a relative
    decrease over a chunk ``<= rtol``, or ``max_iter``; returns ``(x, value, iterations,
    reason)``.  Gradients are analytic (tiny problems: autograd's overhead would dominate)."""
    x = torch.nn.Parameter(x0.detach().clone())
    prev, _ = fun(x.detach())
    if x.numel() == 0 or (stop is not None and stop(x.detach())):
        return x.detach(), prev, 0, "stop"
    opt = torch.optim.LBFGS([x], lr=1.0, max_iter=chunk, max_eval=chunk * 2,
                            tolerance_grad=tol, tolerance_change=0.0, history_size=50,
                            line_search_fn="strong_wolfe")

    def closure():
        value, grad = fun(x.detach())
        if not math.isfinite(value) or not bool(torch.isfinite(grad).all()):
            x.grad = torch.zeros_like(x)  # overflow far out on a line search: reject it
            return torch.tensor(NON_FINITE_VALUE, dtype=DTYPE)
        x.grad = grad
        return torch.tensor(value, dtype=DTYPE)

    done, reason, value = 0, "max_iter", prev
    while done < max_iter:
        before = opt.state[x].get("n_iter", 0) if x in opt.state else 0
        opt.step(closure)
        after = opt.state[x]["n_iter"]
        done += after - before
        value, grad = fun(x.detach())
        if stop is not None and stop(x.detach()):
            reason = "stop"
            break
        if float(grad.abs().max()) <= tol:
            reason = "gradient"
            break
        if after - before < chunk or prev - value <= rtol * abs(value):
            reason = "stalled"
            break
        prev = value
    return x.detach(), value, done, reason


@dataclass(frozen=True, eq=False)
class _Solution:
    p: torch.Tensor  # renormalized reliabilities of the free features
    value: float
    converged: bool
    iterations: int
    detail: str


def _entropy(p: torch.Tensor) -> float:
    return float(bernoulli_entropy(p).sum())


def _solve_lprime(prob: _Problem, z: torch.Tensor, tol: float, max_iter: int) -> _Solution:
    """The paper's ``L'``: minimize ``||grad L||^2 / 2`` over ``(z, d)``."""
    Mf = prob.num_free

    def stop(x):
        return prob.lprime_value_grad(x)[0] <= 0.5 * tol * tol

    x, value, it, why = _lbfgs(prob.lprime_value_grad, torch.cat([z, torch.zeros_like(z)]),
                               max_iter, 0.0, stop=stop)
    detail = f"after {it} L-BFGS iterations ({why})"
    if 2.0 * value > tol * tol:  # ill-conditioned: finish with Gauss-Newton on grad L
        x, lm_it = _polish_lprime(prob, x, tol, max_iter)
        value = prob.lprime_value_grad(x)[0]
        it += lm_it
        detail += f" and {lm_it} Levenberg-Marquardt iterations"
    gnorm = math.sqrt(2.0 * max(value, 0.0))
    return _Solution(torch.sigmoid(x[:Mf] - x[Mf:]), value, gnorm <= tol, it,
                     f"||grad L|| = {gnorm:.3g} {detail}")


def _polish_lprime(prob: _Problem, x: torch.Tensor, tol: float, max_iter: int):
    """Levenberg-Marquardt on the residual of ``L'`` (second-order where L-BFGS crawls on
    the squared gradient); quadratic near a critical point, so a few iterations or none."""
    return _levenberg_marquardt(prob.lprime_residual_jac, x, min(max_iter, POLISH_ITER),
                                lambda x, r: float(r @ r) <= tol * tol)


def _solve_alm(prob: _Problem, z: torch.Tensor, tol: float, constraint_tol: float,
               max_iter: int, max_rounds: int = 50) -> _Solution:
    """Augmented Lagrangian with ``pbar = 1 - p``: minimize ``-H + sum_c w_c (mu_c h_c +
    rho / 2 h_c^2)``, then ``mu += rho h``; ``rho`` grows tenfold when the violation does
    not shrink by 4.  A descent method on ``-H``: it does not stop at saddles."""
    x = z.clone()
    rho, last, best = 10.0, math.inf, math.inf
    mu = -prob.multipliers(z, torch.zeros_like(z))[0] / prob.w  # f's sign is L's opposite
    converged, value, iterations, viol, r = False, math.nan, 0, math.inf, 0
    for r in range(1, max_rounds + 1):  # noqa: B007 - r is reported
        def f(x, mu=mu, rho=rho):
            return prob.alm_value_grad(x, mu, rho)

        x, value, it, _ = _lbfgs(f, x, min(max_iter, ALM_ROUND_ITER), tol, rtol=1e-15)
        iterations += it
        with torch.no_grad():
            h = prob.h_at(torch.sigmoid(x))
        viol = float(h.abs().max())
        if viol <= constraint_tol:
            converged = True
            if viol <= 1e-3 * constraint_tol or viol > 0.5 * best:
                break
        best = min(best, viol)
        mu = mu + rho * h
        if viol > 0.25 * last:
            rho *= 10.0
        last = viol
    return _Solution(torch.sigmoid(x), value, converged, iterations,
                     f"max constraint violation {viol:.3g} after {r} round(s), "
                     f"{iterations} L-BFGS iterations")


def _merged(cons: ObservationConstraints) -> ObservationConstraints:
    """Rows with the same agreement pattern as one row: weight ``W = sum w_c`` and target
    the weighted geometric mean of theirs.  In log space ``sum_c w_c (x - log t_c)^2 = W (x -
    mean)^2 + const``, so the least-squares fit and every later phase are unchanged, with
    far fewer rows (most ``(o, g-hat)`` share the all-agree pattern)."""
    patterns, inverse = torch.unique(cons.agreement, dim=0, return_inverse=True)
    if patterns.shape[0] == cons.num_constraints:
        return cons
    W = cons.weight.new_zeros(patterns.shape[0]).index_add_(0, inverse, cons.weight)
    lt = cons.weight.new_zeros(patterns.shape[0]).index_add_(
        0, inverse, cons.weight * cons.target.log()) / W
    return ObservationConstraints(patterns, lt.exp().clamp_max(1.0), W)


def maxent_observation_step(constraints: ObservationConstraints, init=None, *,
                            objective: str = "lagrangian-gradient", tol: float = 1e-7,
                            inner_tol: float = 1e-10, constraint_tol: float = 1e-6,
                            max_iter: int = 5000, max_rounds: int = 50,
                            max_escapes: int = 3) -> ObservationStepResult:
    """The MaxEnt observation step (Eq. 8; module docs for the method).

    Args:
        constraints: at least one :class:`ObservationConstraints` row.
        init: start point ``[M]`` in ``[0, 1]`` (warm start: the previous ``P*``);
            ``None``: 0.5, the maximum-entropy point.
        objective: ``"lagrangian-gradient"`` (the paper's ``L'``) or
            ``"augmented-lagrangian"``.
        tol: ``||grad L||`` tolerance of ``L'`` for ``converged``.
        inner_tol: gradient tolerance of each augmented-Lagrangian round.
        constraint_tol: consistency threshold on ``max_c |h_c|`` at the least-squares fit.
        max_iter: iteration cap of each phase (least squares, ``L'``, each ALM round).
        max_rounds: rounds of the augmented Lagrangian (also when it rescues ``L'``).
        max_escapes: restarts from a saddle point along its direction of positive
            curvature.
    """
    if not isinstance(constraints, ObservationConstraints):
        raise DataValidationError("constraints", "expected ObservationConstraints",
                                  value=type(constraints).__name__)
    if constraints.num_constraints == 0:
        raise DataValidationError("constraints", "empty: the MaxEnt step needs at least one "
                                  "constraint (an observed step)")
    if objective not in OBJECTIVES:
        raise MDPValidationError("objective", f"expected one of {OBJECTIVES}",
                                 value=objective)
    M = constraints.num_features
    start = (torch.full((M,), 0.5, dtype=DTYPE) if init is None
             else probabilities(init, "init", (M,)).clone())
    for name, value, low in (("max_iter", max_iter, 1), ("max_rounds", max_rounds, 1),
                             ("max_escapes", max_escapes, 0)):
        positive_int(value, name, minimum=low)
    for name, value in (("tol", tol), ("inner_tol", inner_tol),
                        ("constraint_tol", constraint_tol)):
        positive_number(value, name)
    opts = dict(objective=objective, tol=tol, inner_tol=inner_tol,
                constraint_tol=constraint_tol, max_iter=max_iter, max_rounds=max_rounds,
                max_escapes=max_escapes)
    res = _maxent(constraints, start, grouped=True, **opts)
    if not res.local_maximum and max_escapes > 0:
        # A saddle that breaks the symmetry of a feature group: escape in the full space.
        res = _maxent(constraints, res.reliability, grouped=False, **opts)
    return res


def _maxent(constraints: ObservationConstraints, start: torch.Tensor, *, objective: str,
            tol: float, inner_tol: float, constraint_tol: float, max_iter: int,
            max_rounds: int, max_escapes: int, grouped: bool) -> ObservationStepResult:
    """One solve, over feature groups (``grouped``) or over every feature."""
    original = constraints
    constraints = _merged(constraints)
    M = constraints.num_features
    # Features with identical agreement columns form one variable (see _Problem).
    if grouped:
        columns, group, n = torch.unique(constraints.agreement.t(), dim=0,
                                         return_inverse=True, return_counts=True)
    else:
        columns, group, n = constraints.agreement.t(), torch.arange(M), torch.ones(M)
    G = columns.shape[0]
    n = n.to(DTYPE)
    values = torch.zeros(G, dtype=DTYPE).index_add_(0, group, start) / n
    args = (columns.t(), constraints.weight, constraints.target, n)
    free = torch.ones(G, dtype=torch.bool)
    prob = _Problem(*args, free, values)
    z0 = torch.logit(values.clamp(START_CLIP, 1 - START_CLIP))

    # 1. Least squares: consistent or not, and the best achievable kernels.
    z_ls, iterations = _least_squares(prob, z0, max_iter, 0.1 * constraint_tol)
    lp, lq = _logsigmoid(z_ls), _logsigmoid(-z_ls)
    with torch.no_grad():  # consistency is judged on the original rows
        p_full = torch.sigmoid(z_ls)[group]
        ls_max = float((original.log_kernel(p_full) - original.target.log()).abs().max())
    consistent = ls_max <= constraint_tol

    # 2. Features the constraints force onto the boundary are set exactly there.
    p_ls = torch.sigmoid(z_ls)
    hi = (p_ls >= 1 - SNAP_TOL) & (prob.A > 0.5).all(0)
    lo = (p_ls <= SNAP_TOL) & (prob.D > 0.5).all(0)
    snapped = hi | lo
    if snapped.any() and _forced_to_boundary(prob, p_ls, snapped):
        values[hi], values[lo] = 1.0, 0.0
        free = ~snapped
        p_ls, lp, lq = p_ls[free], lp[free], lq[free]
    else:
        snapped = torch.zeros(G, dtype=torch.bool)
    prob = _Problem(*args, free, values)
    if not consistent:
        prob.log_t = prob.log_k(lp, lq)  # the least-squares fits: consistent targets
    z_start = torch.logit(p_ls.clamp(START_CLIP, 1 - START_CLIP))

    # 3. Maximum entropy from the least-squares point, escaping saddle points.
    def solve(z):
        if prob.num_free == 0:
            return _Solution(z, 0.0, True, 0, "no free feature left"), False
        if objective == "augmented-lagrangian":
            return _solve_alm(prob, z, inner_tol, constraint_tol, max_iter, max_rounds), False
        sol = _solve_lprime(prob, z, tol, max_iter)
        if sol.converged:
            return sol, False
        # ||grad L||^2 can stall at a local minimum that is no critical point: descend on
        # -H with the augmented Lagrangian, then polish with L'.
        alm = _solve_alm(prob, z, inner_tol, constraint_tol, max_iter, max_rounds)
        pol = _solve_lprime(prob, torch.logit(alm.p.clamp(START_CLIP, 1 - START_CLIP)),
                            tol, max_iter)
        pol = _Solution(pol.p, pol.value, pol.converged,
                        sol.iterations + alm.iterations + pol.iterations, pol.detail)
        return (pol, True) if pol.converged or pol.value < sol.value else (sol, False)

    def entropy(p):
        return float((prob.n * bernoulli_entropy(p)).sum())

    sol, rescued = solve(z_start)
    iterations += sol.iterations
    local_max, direction = _second_order(prob, sol.p)
    escapes = 0
    while not local_max and escapes < max_escapes:
        escapes += 1
        p_new = (sol.p + ESCAPE_STEP * direction).clamp(START_CLIP, 1 - START_CLIP)
        z_new, it = _least_squares(prob, torch.logit(p_new), max_iter, 0.1 * constraint_tol)
        new, _ = solve(z_new)
        iterations += it + new.iterations
        ok, d = _second_order(prob, new.p)
        if ok or entropy(new.p) > entropy(sol.p):
            sol, local_max, direction = new, ok, d
    values[free] = sol.p
    rel = values[group]
    snapped = snapped[group]
    if local_max:  # the group test sees symmetric perturbations only: test in full
        full = _Problem(constraints.agreement, constraints.weight, constraints.target,
                        torch.ones(M, dtype=DTYPE), ~snapped, rel)
        local_max = _second_order(full, rel[~snapped])[0]
    residuals = original.residuals(rel)
    message = f"{'converged' if sol.converged else 'NOT converged'} ({objective}): {sol.detail}"
    if rescued:
        message += "; L' stalled away from a critical point: augmented Lagrangian, then L'"
    if escapes:
        message += f"; {escapes} saddle-point escape(s)"
    if snapped.any():
        message += f"; features {snapped.nonzero()[:, 0].tolist()} forced to exactly 0 or 1"
    if not local_max:
        message += "; WARNING: a critical point that is not a local maximum of the entropy"
    message += ("; constraints consistent" if consistent else
                f"; constraints INCONSISTENT: max |h| = {ls_max:.3g} at the least-squares "
                "fit, maximum entropy among the least-squares fits")
    return ObservationStepResult(rel, residuals, float(residuals.abs().max()),
                                 _entropy(rel), int(iterations), bool(sol.converged),
                                 bool(consistent), bool(local_max), message)
