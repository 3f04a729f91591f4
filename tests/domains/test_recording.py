"""The recording cache (domains/recording.py) shared by concurrent workers: writers of one
key, publish races; its helpers (cache folder, session chunks, empirical reliability)."""

import json
import multiprocessing as mp
import time

import torch

from rimeo_ppl.data import NoisyTrajectory, Trajectory
from rimeo_ppl.domains import onion_sorting
from rimeo_ppl.domains import recording as rec


def _data(tag: int):
    """A recording that names its writer in every state (the writers differ on purpose:
    the onion recorder is deterministic, which would hide a mixed entry)."""
    noisy = [NoisyTrajectory([tag, tag + 1], [0, 1], [0.5, 0.25])]
    truth = [Trajectory([tag, tag + 2], [0, 1])]
    return noisy, truth


def _states(pair):
    noisy, truth = pair
    return [t.states.tolist() for t in noisy], [t.states.tolist() for t in truth]


def _writer(tag, cache, log_dir, barrier):
    def record():
        (log_dir / f"record-{tag}").write_text("")
        time.sleep(0.3)  # a long recording: the others arrive while it runs
        return _data(tag)

    barrier.wait()
    got = rec.cached_recording("k", record, cache=cache)
    (log_dir / f"got-{tag}.json").write_text(json.dumps(_states(got)))


def test_concurrent_writers_of_one_key_get_one_consistent_entry(tmp_path):
    cache, logs = tmp_path / "cache", tmp_path / "logs"
    logs.mkdir()
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(3)
    procs = [ctx.Process(target=_writer, args=(i * 10, cache, logs, barrier))
             for i in range(3)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=120)
        assert p.exitcode == 0
    got = [json.loads((logs / f"got-{i * 10}.json").read_text()) for i in range(3)]
    assert got[0] == got[1] == got[2]  # every worker replays the same entry
    noisy, truth = got[0]
    assert noisy[0][0] == truth[0][0]  # noisy and truth of one writer, never mixed
    assert _states(rec._read_entry(cache / "k")) == (noisy, truth)
    # the lock let one process record; the others waited and replayed its entry
    assert len(list(logs.glob("record-*"))) == 1
    assert sorted(p.name for p in cache.iterdir()) == [".k.lock", "k"]  # no temporaries


def test_publish_race_keeps_the_first_entry_and_replaces_a_corrupt_one(tmp_path):
    entry = tmp_path / "k"
    first = rec._publish(entry, *_data(1))
    assert _states(first) == _states(_data(1))
    # a second writer without the lock (another node, no flock): the first entry wins
    second = rec._publish(entry, *_data(2))
    assert _states(second) == _states(_data(1))
    assert _states(rec._read_entry(entry)) == _states(_data(1))
    (entry / "noisy.jsonl").write_text("{broken\n")
    assert rec._read_entry(entry) is None
    third = rec._publish(entry, *_data(3))
    assert _states(third) == _states(_data(3)) == _states(rec._read_entry(entry))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["k"]


# ---------------------------------------------------------------------- checked entries
import os  # noqa: E402

import pytest  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from rimeo_ppl.data import save_trajectories  # noqa: E402
from rimeo_ppl.errors import RimeoError  # noqa: E402
from rimeo_ppl.mdp import MDPValidationError  # noqa: E402

SHAPE = rec.EntryShape(count=3, length=4)


def _recording(tag=0, n=3, length=4):
    noisy = [NoisyTrajectory([tag + i] * length, [i % 2] * length, [0.5] * length)
             for i in range(n)]
    truth = [Trajectory([tag + i + 1] * length, [i % 2] * length) for i in range(n)]
    return noisy, truth


class Recorder:
    def __init__(self, tag=0):
        self.calls, self.tag = 0, tag

    def __call__(self):
        self.calls += 1
        return _recording(self.tag)


def _damage(entry, kind, data):
    noisy, truth = entry / "noisy.jsonl", entry / "truth.jsonl"
    if kind == "truth over noisy":
        noisy.write_bytes(truth.read_bytes())
    elif kind == "noisy over truth":
        truth.write_bytes(noisy.read_bytes())
    elif kind == "swapped":
        a, b = noisy.read_bytes(), truth.read_bytes()
        noisy.write_bytes(b)
        truth.write_bytes(a)
    elif kind == "fewer trajectories":
        n, t = _recording()
        save_trajectories(noisy, n[:2])
        save_trajectories(truth, t[:2])
    elif kind == "shorter trajectories":
        n, t = _recording(length=3)
        save_trajectories(noisy, n)
        save_trajectories(truth, t)
    elif kind == "noisy and truth of other lengths":
        save_trajectories(truth, _recording(length=5)[1])
    elif kind == "empty entry":
        save_trajectories(noisy, [])
        save_trajectories(truth, [])
    elif kind == "truncated":
        raw = noisy.read_bytes()
        cut = data.draw(st.integers(0, len(raw) - 2))  # more than the final newline
        noisy.write_bytes(raw[:cut])
    elif kind == "bit flip":
        raw = bytearray(truth.read_bytes())
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] ^= 1 << data.draw(st.integers(0, 7))
        truth.write_bytes(bytes(raw))
    elif kind == "missing truth":
        truth.unlink()
    elif kind == "noisy is a folder":
        noisy.unlink()
        noisy.mkdir()
    elif kind == "entry is a file":
        for f in (noisy, truth):
            f.unlink()
        entry.rmdir()
        entry.write_text("x")
    else:  # pragma: no cover
        raise AssertionError(kind)


DAMAGES = ["truth over noisy", "noisy over truth", "swapped", "fewer trajectories",
           "shorter trajectories", "noisy and truth of other lengths", "empty entry",
           "truncated", "bit flip", "missing truth", "noisy is a folder", "entry is a file"]


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(DAMAGES), data=st.data())
def test_a_damaged_entry_is_recorded_again_never_returned(tmp_path_factory, kind, data):
    cache = tmp_path_factory.mktemp("cache")
    first = rec.cached_recording("k", Recorder(0), cache=cache, shape=SHAPE)
    _damage(cache / "k", kind, data)
    again = Recorder(100)  # a different recording: shows which one came back
    got = rec.cached_recording("k", again, cache=cache, shape=SHAPE)
    if again.calls == 0:  # only a flip that left the entry valid may be replayed
        assert kind == "bit flip" and _states(got) == _states(first)
        return
    assert _states(got) == _states(_recording(100))
    assert _states(rec._read_entry(cache / "k", SHAPE)) == _states(got)  # replaced on disk
    replay = Recorder(200)
    assert _states(rec.cached_recording("k", replay, cache=cache, shape=SHAPE)) == \
        _states(got) and replay.calls == 0


def test_noisy_and_truth_are_told_apart_by_type(tmp_path):
    rec.cached_recording("k", Recorder(0), cache=tmp_path, shape=SHAPE)
    (tmp_path / "k" / "noisy.jsonl").write_bytes((tmp_path / "k" / "truth.jsonl").read_bytes())
    again = Recorder(7)
    noisy, truth = rec.cached_recording("k", again, cache=tmp_path, shape=SHAPE)
    assert again.calls == 1  # ground truth is never passed off as observations
    assert all(isinstance(t, NoisyTrajectory) for t in noisy)
    assert all(type(t) is Trajectory for t in truth)


def test_a_recording_that_does_not_match_its_key_is_refused_not_stored(tmp_path):
    with pytest.raises(MDPValidationError, match="key says 5") as e:
        rec.cached_recording("k", Recorder(0), cache=tmp_path,
                             shape=rec.EntryShape(count=5))
    assert e.value.field == "record"
    assert not (tmp_path / "k").exists()


@pytest.mark.parametrize("where", ["file", "under a file", "env file", "env under a file",
                                   "int", "bool None", "empty", "list"])
def test_the_cache_location_is_checked_up_front(tmp_path, monkeypatch, where):
    f = tmp_path / "f"
    f.write_text("x")
    monkeypatch.delenv("RIMEO_CACHE", raising=False)
    cache, field = {"file": (f, "cache"), "under a file": (f / "sub", "cache"),
                    "env file": (True, "RIMEO_CACHE"),
                    "env under a file": (True, "RIMEO_CACHE"), "int": (123, "cache"),
                    "bool None": (None, "cache"), "empty": ("", "cache"),
                    "list": ([str(tmp_path)], "cache")}[where]
    if where.startswith("env"):
        monkeypatch.setenv("RIMEO_CACHE", str(f if where == "env file" else f / "a" / "b"))
    recorder = Recorder()
    with pytest.raises(MDPValidationError) as e:
        rec.cached_recording("k", recorder, cache=cache, shape=SHAPE)
    assert isinstance(e.value, RimeoError) and e.value.field == field
    assert field in str(e.value) and recorder.calls == 0  # nothing recorded first


def test_an_uncreatable_cache_folder_is_a_clear_error(tmp_path, monkeypatch):
    if os.geteuid() == 0:
        pytest.skip("root can write anywhere")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        with pytest.raises(MDPValidationError, match="cannot create") as e:
            rec.cached_recording("k", Recorder(), cache=ro / "sub", shape=SHAPE)
        assert e.value.field == "cache"
    finally:
        ro.chmod(0o700)


def test_cache_false_records_and_checks(tmp_path):
    assert _states(rec.cached_recording("k", Recorder(3), cache=False, shape=SHAPE)) == \
        _states(_recording(3))
    with pytest.raises(MDPValidationError, match="key"):
        rec.cached_recording("../k", Recorder(), cache=tmp_path)


def test_chunk_sessions_needs_enough():
    with pytest.raises(MDPValidationError, match="need 6"):
        rec.chunk_sessions([], 3, 2)


def test_cache_dir_default(monkeypatch, tmp_path):
    monkeypatch.delenv("RIMEO_CACHE", raising=False)
    assert rec.cache_dir().parts[-3:] == (".cache", "rimeo_ppl", "recorded")
    monkeypatch.setenv("RIMEO_CACHE", str(tmp_path))
    assert rec.cache_dir() == tmp_path
    assert rec.cache_dir(tmp_path / "x") == tmp_path / "x"


def test_empirical_reliability_brute_force():
    m = onion_sorting.mdp()
    psi = m.obs_features
    noisy = [NoisyTrajectory([0, 5, 7], [0, 1, 2], [1.0, 0.5, 0.5])]
    truth = [Trajectory([0, 6, 7], [0, 1, 3])]
    expect = torch.stack([(psi[0, 0] == psi[0, 0]), (psi[5, 1] == psi[6, 1]),
                          (psi[7, 2] == psi[7, 3])]).to(torch.float64).mean(0)
    got = rec.empirical_reliability(m, noisy, truth)
    assert torch.equal(got, expect)
    with pytest.raises(MDPValidationError, match="step by step"):
        rec.empirical_reliability(m, noisy, [Trajectory([0], [0])])
