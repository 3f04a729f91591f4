"""The MaxEnt observation step (Eq. 8) against scipy's SLSQP and least squares."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.optimize import least_squares, minimize

from rimeo_ppl.data import DataValidationError
from rimeo_ppl.inference.maxent_step import (
    OBJECTIVES,
    ObservationConstraints,
    maxent_observation_step,
)
from rimeo_ppl.mdp import DTYPE, MDPValidationError

RECOVERY_TOL = 1e-3


def constraints_from(A, target, weight=None) -> ObservationConstraints:
    A = torch.as_tensor(np.asarray(A), dtype=torch.bool)
    t = torch.as_tensor(target, dtype=DTYPE)
    w = torch.ones_like(t) if weight is None else torch.as_tensor(weight, dtype=DTYPE)
    return ObservationConstraints(A, t, w)


def entropy_np(p):
    return float(-(p * np.log(p) + (1 - p) * np.log(1 - p)).sum())


def targets(A, p):
    A, p = np.asarray(A, dtype=float), np.asarray(p)
    return np.exp(sum(np.where(A[:, j] > 0, np.log(p[j]) if p[j] > 0 else -np.inf,
                               np.log1p(-p[j]) if p[j] < 1 else -np.inf)
                      for j in range(A.shape[1])))


def slsqp_maxent(A_list, target, starts=12, unique=True):
    """The global maximum of the program by SLSQP from several starts (in the full space of
    features: no grouping); with ``unique`` the instance must have a unique one."""
    A = np.array(A_list, dtype=float)
    M = A.shape[1]

    def c_eq(p):
        return A @ np.log(p) + (1 - A) @ np.log(1 - p) - np.log(target)

    rng = np.random.default_rng(0)
    sols = []
    for k in range(starts):
        x0 = np.full(M, 0.5) if k == 0 else rng.uniform(0.05, 0.95, M)
        r = minimize(lambda p: -entropy_np(p), x0, jac=lambda p: np.log(p) - np.log(1 - p),
                     constraints=[{"type": "eq", "fun": c_eq}], method="SLSQP",
                     bounds=[(1e-9, 1 - 1e-9)] * M, options={"ftol": 1e-15, "maxiter": 1000})
        if r.success and np.abs(c_eq(r.x)).max() < 1e-9:
            sols.append(r.x)
    best = max(sols, key=entropy_np)
    for x in sols:
        if unique and entropy_np(x) > entropy_np(best) - 1e-9:
            assert np.abs(x - best).max() < 1e-5
    return best


#: Underdetermined programs, where the maximum-entropy choice matters; the last two have
#: features with identical agreement columns (solved as one group variable).
UNDERDETERMINED = [
    ([[0, 1, 0, 1], [1, 1, 0, 0]], [0.55, 0.82, 0.93, 0.68]),
    ([[0, 0, 1, 1, 0, 1], [1, 0, 0, 1, 1, 1], [0, 1, 0, 1, 1, 0]],
     [0.6, 0.68, 0.56, 0.67, 0.93, 0.93]),
    ([[1, 1, 1, 1, 0, 1], [1, 0, 1, 1, 1, 1], [0, 1, 1, 1, 1, 1]],
     [0.8, 0.9, 0.75, 0.95, 0.85, 0.7]),
    ([[1, 1, 1, 1, 1, 0, 0], [1, 1, 0, 0, 1, 1, 1], [1, 1, 1, 1, 1, 1, 1]],
     [0.8, 0.9, 0.75, 0.95, 0.85, 0.7, 0.9]),
]


@pytest.mark.parametrize("objective", OBJECTIVES)
@pytest.mark.parametrize("instance", range(len(UNDERDETERMINED)))
def test_maxent_matches_slsqp(instance, objective):
    A_list, p_gen = UNDERDETERMINED[instance]
    target = targets(A_list, p_gen)
    cons = constraints_from(A_list, target)
    ref = slsqp_maxent(A_list, target)
    res = maxent_observation_step(cons, objective=objective)
    assert res.converged and res.consistent and res.local_maximum, res.message
    np.testing.assert_allclose(res.reliability.numpy(), ref, atol=1e-6)
    assert res.entropy > entropy_np(ref) - 1e-7
    assert res.max_residual < 1e-6
    torch.testing.assert_close(res.residuals, cons.residuals(res.reliability))


@pytest.mark.parametrize("objective", OBJECTIVES)
@pytest.mark.parametrize("case", ["interior", "noiseless"])
def test_maxent_recovers_true_reliabilities(objective, case):
    """Many constraints with g-hat = g: the unique consistent reliability is recovered."""
    rng = np.random.default_rng(3)
    M, C = 5, 14
    A = rng.random((C, M)) < 0.7
    A[0] = True
    if case == "interior":
        p_true = np.array([0.72, 0.85, 0.62, 0.91, 0.66])
    else:  # two noiseless features: they never disagree (a disagreement has kernel 0)
        p_true = np.array([1.0, 0.7, 0.9, 1.0, 0.8])
        A[:, [0, 3]] = True
    cons = constraints_from(A, targets(A, p_true), rng.integers(1, 4, C))
    res = maxent_observation_step(cons, objective=objective)
    assert res.consistent and res.converged and res.local_maximum, res.message
    assert float((res.reliability - torch.as_tensor(p_true)).abs().max()) < RECOVERY_TOL
    assert torch.isfinite(res.residuals).all() and res.max_residual < 1e-5
    if case == "noiseless":
        assert "forced to exactly 0 or 1" in res.message
        assert torch.equal(res.reliability[[0, 3]], torch.ones(2, dtype=DTYPE))


def test_saddle_point_escaped():
    """p0 p1 = 0.05^2: from the symmetric start the least-squares point p0 = p1 = 0.05 is a
    critical point of L that is an entropy *minimum* along the constraint; the maxima are
    asymmetric.  The two features share one agreement column, so the group solve finds the
    symmetric saddle; the full-space test flags it and the escape breaks the symmetry
    (reference: a 1-D search along the constraint curve)."""
    c = 0.05**2
    cons = constraints_from([[1, 1]], [c])
    stuck = maxent_observation_step(cons, max_escapes=0)
    assert not stuck.local_maximum and "not a local maximum" in stuck.message
    for objective in OBJECTIVES:
        res = maxent_observation_step(cons, objective=objective)
        assert res.local_maximum and res.consistent and "escape" in res.message, res.message

        def neg_h(u):
            return -entropy_np(np.array([math.sqrt(c) * math.exp(u),
                                         math.sqrt(c) * math.exp(-u)]))

        ref = minimize(lambda u: neg_h(u[0]), [1.0], method="Nelder-Mead",
                       bounds=[(0.0, -0.5 * math.log(c) - 1e-9)],
                       options={"xatol": 1e-12, "fatol": 1e-15})
        u = ref.x[0]
        want = sorted([math.sqrt(c) * math.exp(u), math.sqrt(c) * math.exp(-u)])
        np.testing.assert_allclose(sorted(res.reliability.tolist()), want, atol=1e-6)


def test_inconsistent_constraints_least_squares():
    rng = np.random.default_rng(7)
    M, C = 4, 9
    A = rng.random((C, M)) < 0.6
    A[0] = True
    p_gen = rng.uniform(0.6, 0.95, M)
    clean = targets(A, p_gen)
    target = np.clip(clean * np.exp(rng.normal(0, 0.15, C)), 1e-3, 1.0)
    weight = rng.integers(1, 4, C).astype(float)
    cons = constraints_from(A, target, weight)
    Af = A.astype(float)

    def resid(z):
        lp, lq = -np.logaddexp(0, -z), -np.logaddexp(0, z)
        return np.sqrt(weight) * (Af @ lp + (1 - Af) @ lq - np.log(target))

    ref = least_squares(resid, np.zeros(M), method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    p_ref = 1 / (1 + np.exp(-ref.x))
    assert np.abs(resid(ref.x)).max() > 1e-3  # really inconsistent
    for objective in OBJECTIVES:
        res = maxent_observation_step(cons, objective=objective)
        assert not res.consistent and "INCONSISTENT" in res.message
        np.testing.assert_allclose(res.reliability.numpy(), p_ref, atol=1e-7)
        np.testing.assert_allclose(res.residuals.numpy(), targets(A, p_ref) - target,
                                   atol=1e-7)


def test_same_pattern_different_targets_is_inconsistent():
    """g-hat = o everywhere: the all-agree pattern with two targets.  Least squares fits
    the weighted geometric mean; maximum entropy shares it equally."""
    cons = constraints_from([[1, 1, 1], [1, 1, 1]], [0.5, 0.8], [1.0, 3.0])
    res = maxent_observation_step(cons)
    assert not res.consistent
    fit = math.exp((math.log(0.5) + 3 * math.log(0.8)) / 4)
    np.testing.assert_allclose(res.reliability.numpy(), np.full(3, fit ** (1 / 3)), atol=1e-7)


@pytest.mark.parametrize("objective", OBJECTIVES)
def test_warm_start_needs_fewer_iterations(objective):
    A_list, p_gen = UNDERDETERMINED[2]
    t1 = targets(A_list, p_gen)
    first = maxent_observation_step(constraints_from(A_list, t1), objective=objective)
    cons2 = constraints_from(A_list, t1 * np.array([1.01, 0.99, 1.005]))
    cold = maxent_observation_step(cons2, objective=objective)
    warm = maxent_observation_step(cons2, init=first.reliability, objective=objective)
    assert cold.converged and warm.converged
    torch.testing.assert_close(warm.reliability, cold.reliability, rtol=0, atol=1e-6)
    assert warm.iterations < cold.iterations


def test_bad_input():
    cons = constraints_from([[1, 0, 1]], [0.5])
    with pytest.raises(DataValidationError, match="empty"):
        maxent_observation_step(constraints_from(np.zeros((0, 3), dtype=bool), np.zeros(0)))
    with pytest.raises(MDPValidationError, match=r"init: expected shape \[3\]"):
        maxent_observation_step(cons, init=torch.full((4,), 0.5, dtype=DTYPE))
    with pytest.raises(MDPValidationError, match=r"init\[1\]: must lie in \[0, 1\]"):
        maxent_observation_step(cons, init=torch.tensor([0.5, float("nan"), 0.5]))
    with pytest.raises(MDPValidationError, match="objective"):
        maxent_observation_step(cons, objective="penalty")
    with pytest.raises(DataValidationError, match=r"constraints.target, step 0"):
        constraints_from([[True, False]], [float("nan")])
    with pytest.raises(DataValidationError, match=r"constraints.weight"):
        constraints_from([[True, False]], [0.5], [0.0])
    with pytest.raises(DataValidationError, match="constraints"):
        maxent_observation_step("constraints")
    for kwargs in ({"max_iter": 0}, {"max_iter": 2.5}, {"max_rounds": True}, {"tol": 0},
                   {"constraint_tol": float("nan")}, {"max_escapes": -1}, {"inner_tol": "1"}):
        with pytest.raises(MDPValidationError, match=next(iter(kwargs))):
            maxent_observation_step(cons, **kwargs)


def test_analytic_gradients_equal_autograd():
    """The solver's analytic L' residual Jacobian and ALM gradient against autograd of the
    same quantities built from the program's parts."""
    from rimeo_ppl.inference.maxent_step import _merged, _Problem

    rng = np.random.default_rng(2)
    A = rng.random((6, 4)) < 0.6
    cons = _merged(constraints_from(A, targets(A, [0.7, 0.8, 0.9, 0.6]) * 0.97,
                                    rng.integers(1, 4, 6)))
    n = torch.tensor([1.0, 2.0, 1.0, 3.0], dtype=DTYPE)
    prob = _Problem(cons.agreement, cons.weight, cons.target, n,
                    torch.ones(4, dtype=torch.bool), torch.full((4,), 0.5, dtype=DTYPE))
    x = torch.tensor([0.3, -0.2, 1.1, 0.5, 0.1, -0.3, 0.2, 0.05], dtype=DTYPE)
    mult = prob.multipliers(x[:4], x[4:])

    def residual(y):
        p, pbar, logp, logq, h, _, s = prob.parts(y[:4], y[4:])
        v, lam = mult
        g_p = -(logp + 1) + (prob.A.t() @ v) / p + lam
        g_q = -(logq + 1) + (prob.D.t() @ v) / pbar + lam
        return torch.cat([n.sqrt() * g_p, n.sqrt() * g_q, n.sqrt() * s, prob.sw * h])

    r, J = prob.lprime_residual_jac(x)
    torch.testing.assert_close(r, residual(x), rtol=0, atol=1e-12)
    torch.testing.assert_close(J, torch.autograd.functional.jacobian(residual, x), rtol=0,
                               atol=1e-10)
    mu = torch.as_tensor(rng.normal(size=cons.num_constraints))
    z = x[:4].clone().requires_grad_(True)
    p, _, _, _, h, ent, _ = prob.parts(z, torch.zeros(4, dtype=DTYPE))
    f = -ent + (prob.w * (mu * h + 0.5 * 3.0 * h * h)).sum()
    (g,) = torch.autograd.grad(f, z)
    value, grad = prob.alm_value_grad(x[:4], mu, 3.0)
    assert abs(value - float(f.detach())) < 1e-12
    torch.testing.assert_close(grad, g, rtol=0, atol=1e-10)
