"""The recording cache shared by concurrent workers: writers of one key, publish races."""

import json
import multiprocessing as mp
import time

from rimeo_ppl.data import NoisyTrajectory, Trajectory
from rimeo_ppl.domains.onion_sorting import recorded as rec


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
