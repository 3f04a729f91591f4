"""Recorded PyBullet sessions (rimeo_ppl.domains.*.recorded): shapes, determinism, cache."""

import pytest
import torch

import rimeo_ppl.domains.onion_sorting as onion
import rimeo_ppl.domains.perimeter_patrol as patrol
from rimeo_ppl.data import NoisyTrajectory, validate_trajectories
from rimeo_ppl.domains.onion_sorting import recorded as onion_rec
from rimeo_ppl.domains.onion_sorting import sim as onion_sim
from rimeo_ppl.domains.perimeter_patrol import recorded as patrol_rec
from rimeo_ppl.domains.perimeter_patrol import sim as patrol_sim
from rimeo_ppl.mdp import MDPValidationError


def _same(a, b) -> bool:
    return len(a) == len(b) and all(
        torch.equal(x.states, y.states) and torch.equal(x.actions, y.actions)
        and torch.equal(x.confidence, y.confidence) for x, y in zip(a, b))


def _flat(sessions):
    return [t for s in sessions for t in s]


def _forbid_recording(monkeypatch, module):
    def boom(*args, **kwargs):
        raise AssertionError("recorded again instead of replaying the cache")

    monkeypatch.setattr(module, "record_demonstrations", boom)


def test_onion_sessions_cache_and_determinism(tmp_path, monkeypatch):
    monkeypatch.setenv("RIMEO_CACHE", str(tmp_path))
    assert onion.recorded_sessions is onion_rec.recorded_sessions  # lazy export
    first = onion.recorded_sessions(2, 2, 3, seed=0)
    assert len(first) == 2 and all(len(s) == 2 for s in first)
    flat = _flat(first)
    assert all(isinstance(t, NoisyTrajectory) and len(t) == 3 for t in flat)
    assert flat[0].confidence.dtype == torch.float64
    validate_trajectories(onion.mdp(), flat)
    # the same data as a fresh recording, cut in order
    direct, truth = onion_sim.record_demonstrations(4, 3, seed=0)
    assert _same(flat, direct)
    files = sorted(p.name for p in tmp_path.iterdir())
    key = f"onion_sorting-n4-len3-seed0-{onion_rec.recording_version()}"
    assert files == [f"{key}.noisy.jsonl", f"{key}.truth.jsonl"]
    # a cache hit replays without the physics and returns equal data (truth included)
    _forbid_recording(monkeypatch, onion_sim)
    again = onion.recorded_sessions(2, 2, 3, seed=0)
    assert _same(_flat(again), flat)
    n2, t2 = onion_rec.recorded_demonstrations(4, 3, 0)
    assert all(torch.equal(a.states, b.states) and torch.equal(a.actions, b.actions)
               for a, b in zip(t2, truth))
    # same number of trajectories in another session layout: the same recording
    assert _same(_flat(onion.recorded_sessions(1, 4, 3, seed=0)), flat)
    # other keys are not served from this entry
    with pytest.raises(AssertionError, match="recorded again"):
        onion.recorded_sessions(2, 2, 3, seed=1)
    with pytest.raises(AssertionError, match="recorded again"):
        onion.recorded_sessions(2, 2, 3, seed=0, cache=False)
    monkeypatch.setattr(onion_rec, "recording_version", lambda: "p999-changed")
    with pytest.raises(AssertionError, match="recorded again"):
        onion.recorded_sessions(2, 2, 3, seed=0)


def test_onion_other_seed_differs_and_corrupt_cache_is_rerecorded(tmp_path):
    a = _flat(onion.recorded_sessions(1, 2, 2, seed=3, cache=tmp_path))
    b = _flat(onion.recorded_sessions(1, 2, 2, seed=4, cache=tmp_path))
    assert not _same(a, b)
    noisy = next(tmp_path.glob("onion_sorting-n2-len2-seed3-*.noisy.jsonl"))
    noisy.write_text("{not json\n")
    c = _flat(onion.recorded_sessions(1, 2, 2, seed=3, cache=tmp_path))
    assert _same(a, c)
    assert noisy.read_text().startswith('{"states"')


def test_patrol_sessions_chunk_in_view_segments(tmp_path, monkeypatch):
    monkeypatch.setenv("RIMEO_CACHE", str(tmp_path))
    sessions = patrol.recorded_sessions(2, 2, 5, seed=0)
    assert len(sessions) == 2 and all(len(s) == 2 for s in sessions)
    flat = _flat(sessions)
    assert all(isinstance(t, NoisyTrajectory) and 1 <= len(t) <= 5 for t in flat)
    validate_trajectories(patrol.mdp(), flat)
    # the first 4 in-view segments of batches of max(8, 4 * 4) = 16 patrols under seed + 100003 k
    expected, k = [], 0
    while len(expected) < 4:
        expected += patrol_sim.record_demonstrations(
            16, 5, seed=0 + patrol_rec.BATCH_SEED_STRIDE * k)[0]
        k += 1
    assert _same(flat, expected[:4])
    _forbid_recording(monkeypatch, patrol_sim)
    assert _same(_flat(patrol.recorded_sessions(2, 2, 5, seed=0)), flat)


def test_patrol_small_batches_record_until_enough(tmp_path):
    # batches of 1 patrol: many give no in-view segment, so several batches are needed
    noisy, truth = patrol_rec.recorded_demonstrations(3, 4, seed=2, batch=1, cache=tmp_path)
    assert len(noisy) == len(truth) == 3
    assert [len(t) for t in noisy] == [len(t) for t in truth]
    again, _ = patrol_rec.recorded_demonstrations(3, 4, seed=2, batch=1, cache=False)
    assert _same(noisy, again)


@pytest.mark.parametrize("fn", [onion.recorded_sessions, patrol.recorded_sessions])
@pytest.mark.parametrize("args", [(0, 2, 3, 0), (2, 0, 3, 0), (2, 2, 0, 0), (2, 2, 3, -1),
                                  (2.5, 2, 3, 0)])
def test_bad_sizes(fn, args, tmp_path):
    with pytest.raises(MDPValidationError):
        fn(*args[:3], seed=args[3], cache=tmp_path)


def test_chunk_sessions_needs_enough():
    with pytest.raises(MDPValidationError, match="need 6"):
        onion_rec.chunk_sessions([], 3, 2)


def test_cache_dir_default(monkeypatch, tmp_path):
    monkeypatch.delenv("RIMEO_CACHE", raising=False)
    assert onion_rec.cache_dir().parts[-3:] == (".cache", "rimeo_ppl", "recorded")
    monkeypatch.setenv("RIMEO_CACHE", str(tmp_path))
    assert onion_rec.cache_dir() == tmp_path
    assert onion_rec.cache_dir(tmp_path / "x") == tmp_path / "x"


def test_empirical_reliability_brute_force():
    m = onion.mdp()
    psi = m.obs_features
    noisy = [NoisyTrajectory([0, 5, 7], [0, 1, 2], [1.0, 0.5, 0.5])]
    truth = [onion_rec.Trajectory([0, 6, 7], [0, 1, 3])]
    expect = torch.stack([(psi[0, 0] == psi[0, 0]), (psi[5, 1] == psi[6, 1]),
                          (psi[7, 2] == psi[7, 3])]).to(torch.float64).mean(0)
    got = onion_rec.empirical_reliability(m, noisy, truth)
    assert torch.equal(got, expect)
    with pytest.raises(MDPValidationError, match="step by step"):
        onion_rec.empirical_reliability(m, noisy, [onion_rec.Trajectory([0], [0])])


@pytest.mark.parametrize("dom, length", [(onion, 3), (patrol, 5)])
def test_recorded_reliability_of_the_recording(dom, length, tmp_path):
    rec = onion_rec if dom is onion else patrol_rec
    p = dom.recorded_reliability(2, 2, length, seed=0, cache=tmp_path)
    m = dom.mdp()
    assert p.shape == (m.num_obs_features,) and p.dtype == torch.float64
    assert ((p >= 0) & (p <= 1)).all()
    noisy, truth = rec.recorded_demonstrations(4, length, 0, cache=tmp_path)
    assert torch.equal(p, onion_rec.empirical_reliability(m, noisy, truth))
