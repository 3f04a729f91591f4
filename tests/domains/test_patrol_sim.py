"""PyBullet perimeter-patrol simulation: patroller primitives vs the MDP, the observer's
field of view and noise model (against brute force), recorded demonstrations (validity,
out-of-view segments, determinism, I/O) and the breach evaluation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.stats import norm

from rimeo_ppl.data import NoisyTrajectory, Trajectory, load_trajectories
from rimeo_ppl.domains.perimeter_patrol import perception as P
from rimeo_ppl.domains.perimeter_patrol import sim
from rimeo_ppl.domains.perimeter_patrol.mdp import (
    ACTIONS,
    OPEN_CELLS,
    SUCCESS,
    expert_policy,
    factored,
    mdp,
)
from rimeo_ppl.mdp import MDPValidationError


@pytest.fixture(scope="module")
def scene():
    with sim.PatrolScene(seed=5) as sc:
        yield sc


def _uniform():
    m = mdp()
    return torch.full((m.num_states, m.num_actions), 1.0 / m.num_actions, dtype=m.dtype)


def _intended(s: int, a: int) -> int:
    """The MDP's intended outcome (the most probable next state)."""
    return int(mdp().dense_transitions()[s, a].argmax())


def test_move_forward_reaches_the_next_cell_centre_and_turns_rotate(scene):
    fm = factored()
    s = fm.index[(8, 1, 3)]  # long hallway, facing south
    scene.set_patroller(s)
    assert scene.execute("MoveForward", success=True)
    x, y, yaw = scene.patroller_pose()
    np.testing.assert_allclose([x, y], P.cell_center(9, 1), atol=0.1)  # jitter 2 cm
    assert abs(sim._wrap(yaw + math.pi / 2)) < 0.1
    assert fm.states[scene.patroller_state()] == (9, 1, 3)
    assert scene.execute("TurnLeft", success=True)  # south -> east (counter-clockwise)
    assert abs(sim._wrap(scene.patroller_pose()[2])) < 0.1
    assert fm.states[scene.patroller_state()] == (9, 1, 0)
    assert scene.execute("TurnRight", success=True)
    assert scene.execute("TurnRight", success=True)  # east -> south -> west
    assert abs(sim._wrap(scene.patroller_pose()[2] - math.pi)) < 0.1
    assert fm.states[scene.patroller_state()] == (9, 1, 2)
    # A failed move hesitates and stays; Stop and moving into a wall stay.
    assert scene.execute("MoveForward")  # into the wall west of (9, 1): stays (certain)
    assert fm.states[scene.patroller_state()] == (9, 1, 2)
    scene.set_patroller(fm.index[(9, 1, 1)])
    assert not scene.execute("MoveForward", success=False)
    np.testing.assert_allclose(scene.patroller_pose()[:2], P.cell_center(9, 1), atol=0.1)
    scene.execute("Stop")
    assert fm.states[scene.patroller_state()] == (9, 1, 1)
    with pytest.raises(ValueError, match="unknown action"):
        scene.execute(7)


def test_every_pair_lands_on_the_mdp_intended_outcome(scene):
    m = mdp()
    for s in range(m.num_states):
        for a in range(m.num_actions):
            scene.set_patroller(s)
            scene.execute(a, success=True)
            assert scene.patroller_state() == _intended(s, a), (factored().states[s],
                                                                ACTIONS[a])


def test_outcome_frequency_is_the_mdp_success_probability(scene):
    fm = factored()
    n, ok = 400, 0
    for _ in range(n):
        scene.set_patroller(fm.index[(5, 1, 3)])
        ok += scene.execute("MoveForward")
        assert fm.states[scene.patroller_state()] in ((5, 1, 3), (6, 1, 3))
    sd = math.sqrt(SUCCESS * (1 - SUCCESS) / n)
    assert abs(ok / n - SUCCESS) < 4 * sd, ok


def test_field_of_view_is_the_top_row_and_walls_occlude(scene):
    fm = factored()
    rng = np.random.default_rng(0)
    for r, c in OPEN_CELLS:
        scene.set_patroller(fm.index[(r, c, 0)])
        reading = scene.sense(rng)
        assert reading.visible == (r == 0), (r, c)  # column 1 is behind the walls
        if reading.visible:
            assert reading.fraction == 1.0
            assert reading.sigma_pos == pytest.approx(
                scene.observer.pos_sigma0 + scene.observer.pos_sigma_per_m
                * reading.distance)
    # A shorter range or a turned sensor loses the far end / everything.
    short = P.Observer(max_range=3.0)
    scene.set_patroller(fm.index[(0, 2, 0)])
    assert not P.sense(scene.client, short, scene.patroller, rng).visible
    away = P.Observer(yaw=0.0)
    assert not P.sense(scene.client, away, scene.patroller, rng).visible
    # Without the walls the hallway would be in the cone: the rays are what hide it.
    ctr = np.array([[*P.cell_center(2, 1), 0.1]])
    assert P.Observer(max_range=20, fov=math.radians(179)).in_cone(ctr).all()


def test_state_posterior_matches_the_gaussian_masses():
    st = np.asarray(factored().states)
    reading = P.PoseReading(True, 1.0, 5.0, (3.3, -0.2), 0.4, 0.35, 0.3)
    logq = P.state_log_posterior(reading, st[:, 0], st[:, 1], st[:, 2])
    x, y = P.cell_center(st[:, 0], st[:, 1]).T

    def mass(lo, hi, mu, sd):  # Gaussian mass of [lo, hi], from the nearer tail
        a, b = (lo - mu) / sd, (hi - mu) / sd
        return np.where(a > 0, norm.sf(a) - norm.sf(b), norm.cdf(b) - norm.cdf(a))

    cell = mass(x - .5, x + .5, 3.3, .35) * mass(y - .5, y + .5, -.2, .35)
    ang = st[:, 2] * math.pi / 2
    head = sum(mass(ang - math.pi / 4 + k, ang + math.pi / 4 + k, 0.4, 0.3)
               for k in (-2 * math.pi, 0, 2 * math.pi))
    want = cell * head / (cell * head).sum()
    np.testing.assert_allclose(np.exp(logq), want, rtol=1e-9, atol=1e-300)
    assert int(np.argmax(logq)) == factored().index[(0, 3, 0)]
    # Far tails stay finite in log space (no NaN, no -inf for reachable cells).
    far = P.PoseReading(True, 1.0, 5.0, (8.0, -16.0), 0.0, 0.05, 0.05)
    assert np.isfinite(P.state_log_posterior(far, st[:, 0], st[:, 1], st[:, 2])).all()


def test_pair_posterior_against_brute_force():
    rng = np.random.default_rng(1)
    m = mdp()
    T = m.dense_transitions().numpy()
    allowed = m.allowed.numpy()
    q = rng.dirichlet(np.ones(m.num_states))
    q2 = rng.dirichlet(np.ones(m.num_states))
    got = P.pair_posterior(np.log(q), np.log(q2), T, allowed)
    want = np.zeros_like(got)
    for s in range(m.num_states):
        for a in range(m.num_actions):
            want[s, a] = q[s] * sum(T[s, a, t] * q2[t] for t in np.flatnonzero(T[s, a]))
    np.testing.assert_allclose(got, want / want.sum(), rtol=1e-10)


@pytest.fixture(scope="module")
def recorded():
    return sim.demonstration_steps(30, 20, seed=0)


def test_out_of_view_steps_are_dropped_and_trajectories_split(recorded):
    fm = factored()
    num_in = 0
    for steps in recorded:
        for a, b in zip(steps, steps[1:]):  # the ground truth is one chained trajectory
            assert a.next_state == b.true_state
        for r in steps:
            # Observed iff the patroller is in the top row before and after the step.
            assert r.in_view == (fm.states[r.true_state][0] == 0
                                 and fm.states[r.next_state][0] == 0)
            assert (r.perceived is not None) == r.in_view
        segs = sim.in_view_segments(steps)
        assert sum(len(sg) for sg in segs) == sum(r.in_view for r in steps)
        for sg in segs:
            for a, b in zip(sg, sg[1:]):
                assert a.next_state == b.true_state  # consecutive steps only
        num_in += sum(r.in_view for r in steps)
    frac = num_in / (30 * 20)
    print(f"patrol in-view fraction: {frac:.3f}")
    assert 0.05 < frac < 0.5


def test_observation_accuracy_is_above_chance_and_imperfect(recorded):
    obs = [r for steps in recorded for r in steps if r.in_view]
    pair = np.mean([r.perceived.state == r.true_state and r.perceived.action == r.true_action
                    for r in obs])
    state = np.mean([r.perceived.state == r.true_state for r in obs])
    action = np.mean([r.perceived.action == r.true_action for r in obs])
    conf = np.array([r.perceived.confidence for r in obs])
    print(f"patrol perception: pair {pair:.3f} state {state:.3f} action {action:.3f} "
          f"mean confidence {conf.mean():.3f} ({len(obs)} observed steps)")
    assert 0.5 < pair < 1.0
    assert ((conf > 0) & (conf <= 1)).all()
    correct = np.array([r.perceived.state == r.true_state for r in obs])
    assert conf[correct].mean() > conf[~correct].mean()  # confidence is informative


def test_record_demonstrations_valid_deterministic_and_saved(tmp_path):
    m = mdp()
    noisy, truth = sim.record_demonstrations(12, 15, seed=3, policy=_uniform(),
                                             save_to=tmp_path)
    assert len(noisy) == len(truth) > 0
    T = m.dense_transitions()
    for nt, tr in zip(noisy, truth):
        assert isinstance(nt, NoisyTrajectory) and isinstance(tr, Trajectory)
        assert len(nt) == len(tr)
        assert (m.pair_index[nt.states, nt.actions] >= 0).all()  # valid pairs
        assert ((nt.confidence > 0) & (nt.confidence <= 1)).all()
        for t in range(len(tr) - 1):
            assert T[tr.states[t], tr.actions[t], tr.states[t + 1]] > 0
    noisy2, truth2 = sim.record_demonstrations(12, 15, seed=3, policy=_uniform())
    assert noisy == noisy2 and truth == truth2
    noisy3, _ = sim.record_demonstrations(12, 15, seed=4, policy=_uniform())
    assert noisy3 != noisy
    assert load_trajectories(tmp_path / "noisy.jsonl") == noisy
    assert load_trajectories(tmp_path / "truth.jsonl") == truth
    with pytest.raises(MDPValidationError):
        sim.record_demonstrations(1, 3, policy=torch.zeros(3, 4))


def test_detection_matrix_spot_checks():
    fm = factored()
    D = sim.detection_matrix(2)
    cid = {c: i for i, c in enumerate(OPEN_CELLS)}
    seen = {OPEN_CELLS[i] for i in np.flatnonzero(D[fm.index[(0, 5, 0)]])}
    assert seen == {(0, 5), (0, 6), (0, 7)}  # S = (0, 8) is out of sight
    assert {OPEN_CELLS[i] for i in np.flatnonzero(D[fm.index[(0, 1, 1)]])} == {(0, 1)}
    assert {OPEN_CELLS[i] for i in np.flatnonzero(D[fm.index[(0, 1, 3)]])} == {
        (0, 1), (1, 1), (2, 1)}
    assert not D[fm.index[(0, 2, 2)], cid[(1, 1)]]  # no seeing around the corner


def test_plan_breach_shortest_path_and_avoidance():
    fm = factored()
    H = 60
    empty = np.zeros((H + 1, mdp().num_states))
    plan = sim.plan_breach(empty)
    assert plan is not None and plan.risk == 0.0
    assert plan.cells[0] == sim.START and plan.cells[-1] == sim.GOAL
    assert len(plan.cells) == 24  # 7 cells west, 16 south
    for a, b in zip(plan.cells, plan.cells[1:]):
        assert abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1
    # A patroller parked in the hallway facing north blocks every path.
    b = np.zeros_like(empty)
    b[:, fm.index[(8, 1, 1)]] = 1.0
    assert sim.plan_breach(b) is None
    # Under the expert's predicted motion the learner waits, then follows it.
    b0 = np.zeros(mdp().num_states)
    b0[fm.index[(0, 3, 2)]] = 1.0
    plan = sim.plan_breach(sim.predict_patroller(expert_policy(), b0, 120))
    assert plan is not None and plan.risk <= 0.2 and len(plan.cells) > 24


def test_evaluate_breach_expert_prediction_beats_uniform():
    exp = sim.evaluate_breach(expert_policy(), trials=12, seed=0)
    uni = sim.evaluate_breach(_uniform(), trials=12, seed=0)
    print(f"patrol breach success: expert prediction {exp.success_rate:.3f} "
          f"{exp.to_dict()}, uniform prediction {uni.success_rate:.3f} {uni.to_dict()}")
    for r in (exp, uni):
        assert 0.0 <= r.success_rate <= 1.0 and r.trials == 12
        assert r.successes + r.detections + r.timeouts == 12
    assert exp.success_rate >= uni.success_rate
    assert exp.success_rate >= 0.75
    assert sim.evaluate_breach(expert_policy(), trials=12, seed=0) == exp


def test_another_vantage_point_sees_the_long_hallway():
    fm = factored()
    recs = sim.demonstration_steps(10, 20, seed=2, observer=P.HALLWAY_OBSERVER)
    cells = {fm.states[s][:2] for steps in recs for r in steps if r.in_view
             for s in (r.true_state, r.next_state)}
    assert cells and cells <= {(r, 1) for r in range(9, 17)}


def test_evaluate_breach_greedy_predicts_with_the_most_probable_action():
    exp = expert_policy()
    soft = 0.5 * exp + 0.5 * _uniform()  # the expert's action stays the most probable
    greedy = sim.evaluate_breach(soft, trials=4, seed=1, greedy=True)
    assert greedy == sim.evaluate_breach(exp, trials=4, seed=1)
