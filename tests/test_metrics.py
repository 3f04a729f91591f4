import math

import pytest
import torch

from rimeo_ppl import MDPValidationError, TabularMDP, optimal_policy, soft_policy
from rimeo_ppl.metrics import (
    expected_value_difference,
    inverse_learning_error,
    kl_reliability,
    learned_behavior_accuracy,
    log_likelihood_trend,
)

D = torch.float64


def _mdp(seed=0, S=5, A=3, K=3):
    g = torch.Generator().manual_seed(seed)
    T = torch.rand(S, A, S, generator=g, dtype=D)
    T /= T.sum(-1, keepdim=True)
    phi = torch.rand(S, A, K, generator=g, dtype=D)
    return TabularMDP(T, phi, torch.full((S,), 1.0 / S, dtype=D), 0.9), g


def test_lba_exact_and_ties():
    expert = torch.eye(3, dtype=D)[[0, 1, 2, 0]]
    learned = torch.tensor([[0.9, 0.1, 0.0], [0.2, 0.7, 0.1], [0.5, 0.5, 0.0],
                            [1 / 3, 1 / 3, 1 / 3]], dtype=D)
    # state 2: expert action 2 not among the tied {0, 1} -> 0; state 3: 3-way tie -> 1/3
    assert learned_behavior_accuracy(learned, expert) == pytest.approx((1 + 1 + 0 + 1 / 3) / 4)
    assert learned_behavior_accuracy(expert, expert) == 1.0
    assert learned_behavior_accuracy(learned, expert, states=[0, 1]) == 1.0


def test_lba_ignores_disallowed_actions():
    mdp, _ = _mdp()
    allowed = torch.ones(5, 3, dtype=torch.bool)
    allowed[:, 2] = False
    mdp = TabularMDP(mdp.transitions, mdp.reward_features, mdp.initial, 0.9, allowed=allowed)
    expert = torch.zeros(5, 3, dtype=D)
    expert[:, 0] = 1.0
    learned = torch.zeros(5, 3, dtype=D)
    learned[:, 0] = 1.0
    learned[:, 2] = 5.0  # mass on a disallowed action must not count
    assert learned_behavior_accuracy(learned, expert, mdp) == 1.0


def test_lba_shape_error():
    with pytest.raises(MDPValidationError, match="learned_policy"):
        learned_behavior_accuracy(torch.ones(3, 2), torch.ones(3, 3))


def test_kl_reliability_formula_and_edges():
    p = torch.tensor([0.7, 0.9, 1.0, 1.0], dtype=D)
    q = torch.tensor([0.6, 0.9, 1.0, 0.8], dtype=D)

    def kl(a, b):
        out = 0.0
        for x, y in ((a, b), (1 - a, 1 - b)):
            if x > 0:
                out += x * math.log(x / y)
        return out

    want = sum(kl(float(a), float(min(max(b, 1e-6), 1 - 1e-6))) for a, b in zip(p, q))
    assert kl_reliability(p, q) == pytest.approx(want, rel=1e-12)
    assert kl_reliability(p, p) == pytest.approx(0.0, abs=1e-5)
    # an estimate of exactly 0 against a noisy truth stays finite (clipped)
    v = kl_reliability(torch.tensor([0.5], dtype=D), torch.tensor([0.0], dtype=D))
    assert math.isfinite(v) and v > 5
    with pytest.raises(MDPValidationError, match="p_est"):
        kl_reliability(p, q[:2])
    with pytest.raises(MDPValidationError, match="p_true"):
        kl_reliability(torch.tensor([1.5]), torch.tensor([0.5]))


def test_ile_and_evd():
    mdp, g = _mdp(1)
    theta = torch.randn(3, generator=g, dtype=D)
    expert = optimal_policy(mdp, theta)
    assert inverse_learning_error(mdp, theta, expert) == pytest.approx(0.0, abs=1e-12)
    assert expected_value_difference(mdp, theta, expert) == pytest.approx(0.0, abs=1e-12)
    worse = soft_policy(mdp, -theta)
    assert inverse_learning_error(mdp, theta, worse) > 0
    assert expected_value_difference(mdp, theta, worse) > 0
    # EVD of the uniform policy by direct Monte-Carlo-free computation
    uni = torch.full((5, 3), 1 / 3, dtype=D)
    r = mdp.rewards(theta)
    P = torch.einsum("sa,sap->sp", uni, mdp.transitions)
    v_uni = torch.linalg.solve(torch.eye(5, dtype=D) - 0.9 * P, (uni * r).sum(-1))
    Pe = torch.einsum("sa,sap->sp", expert, mdp.transitions)
    v_e = torch.linalg.solve(torch.eye(5, dtype=D) - 0.9 * Pe, (expert * r).sum(-1))
    assert expected_value_difference(mdp, theta, uni) == pytest.approx(
        float(mdp.initial @ (v_e - v_uni)), rel=1e-10)
    assert inverse_learning_error(mdp, theta, uni) == pytest.approx(
        float((v_e - v_uni).abs().sum() / v_e.abs().sum()), rel=1e-10)


def test_log_likelihood_trend():
    tr = log_likelihood_trend([-5.0, -6.0, -4.0, -3.0, -3.0])
    assert tr.increments == (-1.0, 2.0, 1.0, 0.0)
    assert tr.monotone_from == 1
    assert log_likelihood_trend([-1.0, -2.0]).monotone_from == 1
    assert log_likelihood_trend([-3.0, -2.0]).monotone_from == 0


def test_metric_input_checks():
    import pytest as _pytest

    from rimeo_ppl.mdp import MDPValidationError
    from rimeo_ppl.metrics import kl_reliability, learned_behavior_accuracy, log_likelihood_trend

    p = torch.tensor([[0.9, 0.1], [0.2, 0.8], [0.5, 0.5]])
    e = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    # index lists, nonzero() columns and boolean masks select the same states
    for states in ([0, 1], torch.tensor([[0], [1]]), torch.tensor([True, True, False])):
        assert learned_behavior_accuracy(p, e, states=states) == 0.5
    for bad in ([], [3], [0.5], [True], "a"):
        with _pytest.raises(MDPValidationError, match="states"):
            learned_behavior_accuracy(p, e, states=bad)
    with _pytest.raises(MDPValidationError, match="learned_policy: must be finite"):
        learned_behavior_accuracy(torch.full((3, 2), float("nan")), e)
    for bad in ([float("nan"), 0.5], [1.5, 0.5], [-0.1, 0.5]):
        with _pytest.raises(MDPValidationError, match="p_est"):
            kl_reliability([0.5, 0.5], bad)  # was a silent NaN for a NaN estimate
    with _pytest.raises(MDPValidationError, match="eps"):
        kl_reliability([0.5], [0.5], eps=0.0)
    with _pytest.raises(MDPValidationError, match="values: must be finite"):
        log_likelihood_trend([1.0, float("nan")])
    with _pytest.raises(MDPValidationError, match="values"):
        log_likelihood_trend(None)


def test_lba_takes_either_shape_against_either_and_compares_first_steps():
    g = torch.Generator().manual_seed(3)
    first = torch.rand(6, 4, generator=g, dtype=D)
    expert = torch.eye(4, dtype=D)[torch.tensor([0, 1, 2, 3, 0, 1])]
    first[:3] += 2 * expert[:3]                       # right in states 0-2 only
    later = torch.rand(5, 6, 4, generator=g, dtype=D)
    finite = torch.cat([first[None], later])        # [H, S, A]: step 0 is `first`
    want = learned_behavior_accuracy(first, expert)
    assert 0 < want < 1
    for lp in (first, finite):
        for ep in (expert, torch.stack([expert, expert.flip(-1)])):
            assert learned_behavior_accuracy(lp, ep) == want
    with pytest.raises(MDPValidationError, match=r"\[S, A\].*\[H, S, A\]"):
        learned_behavior_accuracy(torch.ones(2, 3, 6, 4), expert)
    with pytest.raises(MDPValidationError, match="first steps"):
        learned_behavior_accuracy(torch.ones(3, 5, 4), expert)


class _Problem:  # what LBA reads from a converted problem (interop.TabularProblem)
    def __init__(self, mdp, absorbing):
        self._mdp, self.absorbing_states = mdp, absorbing

    def mdp(self):
        return self._mdp


def test_lba_leaves_out_a_problems_absorbing_states_and_says_so():
    mdp, _ = _mdp(S=5, A=3)
    expert = torch.eye(3, dtype=D)[torch.tensor([0, 1, 2, 0, 1])]
    learned = expert.clone()
    learned[3:] = torch.eye(3, dtype=D)[2]           # wrong in states 3 and 4
    absorbing = torch.tensor([False, False, False, True, True])
    plain = learned_behavior_accuracy(learned, expert, mdp)
    assert plain == pytest.approx(3 / 5) and plain.excluded == () and plain.num_states == 5
    got = learned_behavior_accuracy(learned, expert, _Problem(mdp, absorbing))
    assert got == 1.0 and got.excluded == (3, 4) and got.num_states == 3
    assert "2 absorbing states excluded" in repr(got)
    # explicit states win; an all-absorbing problem is scored over every state
    assert learned_behavior_accuracy(learned, expert, _Problem(mdp, absorbing),
                                     states=[3, 4]) == 0.0
    assert learned_behavior_accuracy(learned, expert,
                                     _Problem(mdp, torch.ones(5, dtype=torch.bool))) == plain


def test_misperception_counts_wrong_steps_and_features():
    from rimeo_ppl.data import NoisyTrajectory, Trajectory
    from rimeo_ppl.metrics import misperception

    S, A = 4, 2
    T = torch.full((S, A, S), 1.0 / S, dtype=D)
    psi = torch.cat([torch.eye(S, dtype=D)[:, None, :].expand(S, A, S),
                     torch.eye(A, dtype=D)[None].expand(S, A, A)], -1)  # M = 6
    mdp = TabularMDP(T, torch.ones(S, A, 1, dtype=D), torch.full((S,), 0.25, dtype=D), 0.9,
                     obs_features=psi)
    truth = [Trajectory([0, 1, 2], [0, 0, 1]), Trajectory([3], [1])]
    noisy = [NoisyTrajectory([0, 2, 2], [1, 0, 1]), NoisyTrajectory([3], [1])]
    m = misperception(mdp, noisy, truth)
    # step 0: action wrong (2 bits), step 1: state wrong (2 bits); 4 steps, 24 bits
    assert m.steps == 4 and m.wrong_steps == 0.5 and m.wrong_features == pytest.approx(4 / 24)
    assert m.per_feature.tolist() == [0, 0.25, 0.25, 0, 0.25, 0.25]
    with pytest.raises(MDPValidationError, match=r"noisy\[1\]"):
        misperception(mdp, [noisy[0], NoisyTrajectory([3, 3], [1, 1])], truth)
