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
from rimeo_ppl.domains.recording import empirical_reliability
from rimeo_ppl.mdp import MDPValidationError
from rimeo_ppl.problem import labelled_seed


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
    key = f"onion_sorting-n4-len3-seed0-{onion_rec.recording_version()}"
    assert sorted(p.name for p in tmp_path.iterdir()) == [f".{key}.lock", key]
    assert sorted(p.name for p in (tmp_path / key).iterdir()) == ["noisy.jsonl",
                                                                   "truth.jsonl"]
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
    noisy = next(tmp_path.glob("onion_sorting-n2-len2-seed3-*")) / "noisy.jsonl"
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


@pytest.mark.parametrize("dom, length", [(onion, 3), (patrol, 5)])
def test_recorded_reliability_of_the_recording(dom, length, tmp_path):
    rec = onion_rec if dom is onion else patrol_rec
    p = dom.recorded_reliability(2, 2, length, seed=0, cache=tmp_path)
    m = dom.mdp()
    assert p.shape == (m.num_obs_features,) and p.dtype == torch.float64
    assert ((p >= 0) & (p <= 1)).all()
    noisy, truth = rec.recorded_demonstrations(4, length, 0, cache=tmp_path)
    assert torch.equal(p, empirical_reliability(m, noisy, truth))


@pytest.mark.parametrize("dom, rec, length", [(onion, onion_rec, 3), (patrol, patrol_rec, 5)])
def test_labelled_calibration_recording(dom, rec, length, tmp_path, monkeypatch):
    monkeypatch.setenv("RIMEO_CACHE", str(tmp_path))
    assert dom.recorded_labelled is rec.recorded_labelled  # the problem's hook
    noisy, truth = dom.labelled(2, 0, data="recorded")
    assert len(noisy) == len(truth) == 2 and all(isinstance(t, NoisyTrajectory) for t in noisy)
    assert [len(t) for t in noisy] == [len(t) for t in truth]  # step by step
    assert all(1 <= len(t) <= length for t in truth)
    validate_trajectories(dom.mdp(), truth)
    # a recording of its own, under the labelled seed: never a run's recording
    seed = labelled_seed(0)
    entries = [p.name for p in tmp_path.iterdir() if not p.name.startswith(".")]
    assert len(entries) == 1 and f"-seed{seed}-" in entries[0]
    again, _ = rec.recorded_demonstrations(2, length, seed, cache=False)
    assert _same(noisy, again)
    run = _flat(dom.recorded_sessions(1, 2, length, seed=0, cache=tmp_path))
    assert not _same(noisy, run)
