"""Resumable execution: the output folder first, shards as runs finish, resume after a
kill (bit-identical merge), Ctrl-C, retries, foreign and corrupt shards, merge checks."""

import csv
import json
import logging
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rimeo_ppl.cli import main
from rimeo_ppl.experiments import experiment, run_experiment, run_one
from rimeo_ppl.experiments.runner import merge
from rimeo_ppl.experiments.schedule import (
    Cell,
    OutputFolderError,
    RunsFailedError,
    ShardMismatchError,
    execute,
    load_shard,
    shard_path,
)

SMALL = {"runs": 3, "sessions": 2, "methods": ("rimeo", "mlirl")}
ROOT = Path(__file__).resolve().parents[2]


def _never(spec, run):
    raise AssertionError("a run started")


def _rows(folder, *, timing: bool):
    """results.csv rows, with or without the measured times."""
    with open(Path(folder) / "results.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    return [r for r in rows if (r[4] == "seconds") == timing or r[0] == "experiment"]


def assert_same_results(a, b):
    """Every value of two results folders equal, bit for bit, but the measured times."""
    za, zb = np.load(Path(a) / "runs.npz"), np.load(Path(b) / "runs.npz")
    assert sorted(za.files) == sorted(zb.files)
    for k in za.files:
        assert za[k].dtype == zb[k].dtype and np.array_equal(za[k], zb[k]), k
    assert _rows(a, timing=False) == _rows(b, timing=False)
    ja, jb = (json.loads((Path(f) / "results.json").read_text()) for f in (a, b))
    for j in (ja, jb):
        j.pop("wall_seconds")
        for rec in j["methods"].values():
            rec.pop("seconds")
    assert ja == jb


# ---------------------------------------------------------------------- the folder first
def test_an_unwritable_output_folder_fails_before_any_run(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    spec = experiment("onion-sim", **SMALL)
    for out in (blocker, blocker / "sub"):
        with pytest.raises(OutputFolderError, match=re.escape(str(blocker))):
            execute([Cell(spec, out)], task=_never, progress=False)
    t0 = time.perf_counter()
    with pytest.raises(SystemExit) as e:
        main(["experiment", "onion-sim", "--out", str(blocker / "sub"), "--no-progress"])
    assert e.value.code == 2 and "cannot write results there" in capsys.readouterr().err
    assert time.perf_counter() - t0 < 30  # (a 50-run experiment would take minutes)


_SEEN: list = []


def _checking_task(spec, run):
    """Each run starts after the shards of the runs before it were written."""
    out = _SEEN[0]
    assert [shard_path(out, r).exists() for r in range(spec.runs)] == [
        r < run for r in range(spec.runs)]
    return run_one(spec, run)


def test_each_shard_is_written_as_its_run_finishes(tmp_path):
    spec = experiment("onion-sim", **SMALL)
    _SEEN[:] = [tmp_path]
    per_run = execute([Cell(spec, tmp_path)], task=_checking_task, progress=False)[0]
    assert [r.run for r in per_run] == [0, 1, 2]
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == [
        "run-00000.npz", "run-00001.npz", "run-00002.npz"]  # no temporaries left
    # a shard holds exactly the run's result
    again = load_shard(shard_path(tmp_path, 1))
    assert again.metrics == per_run[1].metrics and again.config == spec.config()
    assert again.evaluations == per_run[1].evaluations
    for k, v in per_run[1].arrays.items():
        assert np.array_equal(again.arrays[k], v) and again.arrays[k].dtype == v.dtype


# ---------------------------------------------------------------------- kill and resume
def _command(out, *extra):
    return [sys.executable, "-m", "rimeo_ppl", "experiment", "onion-sim", "--runs", "6",
            "--sessions", "3", "--methods", "rimeo,mlirl", "--no-progress", "--out",
            str(out), *extra]


def _start_and_signal(cmd, out, sig, *, at_least=1):
    """Start ``cmd`` in its own process group and send ``sig`` to the group once
    ``at_least`` shards exist; returns (process, shard names seen then)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    # SIGINT back to its default in the child: a test run started in the background by a
    # non-interactive shell inherits SIGINT ignored, and Python then never raises
    # KeyboardInterrupt
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        shards = sorted(p.name for p in (out / "runs").glob("run-*.npz")) \
            if (out / "runs").exists() else []
        if len(shards) >= at_least:
            os.killpg(proc.pid, sig)
            return proc, shards
        time.sleep(0.02)
    proc.kill()
    raise AssertionError(f"no shard appeared: {proc.communicate()}")


def test_a_killed_experiment_resumes_to_the_uninterrupted_result(tmp_path):
    out = tmp_path / "resumed"
    proc, seen = _start_and_signal(_command(out), out, signal.SIGKILL)
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    kept = {p.name: p.read_bytes() for p in (out / "runs").glob("run-*.npz")}
    assert 1 <= len(kept) < 6 and set(seen) <= set(kept)
    assert not (out / "results.csv").exists()  # the merge waits for every run
    assert main(_command(out)[3:]) == 0  # the same command again
    for name, data in kept.items():  # finished runs were not run again
        assert (out / "runs" / name).read_bytes() == data
    assert main(_command(tmp_path / "whole")[3:]) == 0
    assert_same_results(out, tmp_path / "whole")


def test_ctrl_c_keeps_finished_shards_and_stops_the_workers(tmp_path):
    out = tmp_path / "out"
    # 20 sessions a run (the last --sessions wins): the remaining runs cannot all finish
    # between the first shard and the signal, even on a starved machine
    proc, _ = _start_and_signal(_command(out, "--jobs", "2", "--sessions", "20"), out,
                                signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "run the same command again to resume" in err
    names = sorted(p.name for p in (out / "runs").iterdir())
    assert names and all(n.startswith("run-") and n.endswith(".npz") for n in names)
    assert f"interrupted: {len(names)} of 6 runs finished and kept" in err
    for n in names:
        load_shard(out / "runs" / n)  # complete shards only


# ---------------------------------------------------------------------- failures
def _flaky_task(spec, run):
    """Run 1 always fails; run 2 fails on its first try (a marker file remembers it)."""
    marker = Path(os.environ["RIMEO_TEST_MARKERS"]) / f"tried-{run}"
    first = not marker.exists()
    marker.write_text("")
    if run == 1 or (run == 2 and first):
        raise RuntimeError(f"flaky run {run}")
    return run_one(spec, run)


def test_a_failing_run_is_retried_once_then_reported_while_the_others_go_on(
        tmp_path, monkeypatch, caplog):
    monkeypatch.setenv("RIMEO_TEST_MARKERS", str(tmp_path))
    spec = experiment("onion-sim", runs=4, sessions=1, methods=("rimeo",))
    out = tmp_path / "out"
    with caplog.at_level(logging.WARNING, logger="rimeo_ppl.experiments"):
        with pytest.raises(RunsFailedError) as e:
            execute([Cell(spec, out)], task=_flaky_task, progress=False)
    (fail,) = e.value.failures
    assert (fail.run, fail.tries) == (1, 2) and "flaky run 1" in fail.error
    assert "RuntimeError" in fail.traceback
    assert "3 finished" in str(e.value)
    assert "run 2 failed (RuntimeError: flaky run 2); trying again" in caplog.text
    assert sorted(p.name for p in (out / "runs").iterdir()) == [
        "run-00000.npz", "run-00002.npz", "run-00003.npz"]
    # the next execution runs only the missing run
    per_run = execute([Cell(spec, out)], task=_resume_only_run_1, progress=False)[0]
    assert [r.run for r in per_run] == [0, 1, 2, 3]


def _resume_only_run_1(spec, run):
    assert run == 1, run
    return run_one(spec, run)


# ---------------------------------------------------------------------- shards on disk
def test_shards_of_another_configuration_are_refused_and_more_runs_reuse_them(tmp_path):
    spec = experiment("onion-sim", runs=2, sessions=1, methods=("rimeo",))
    execute([Cell(spec, tmp_path)], progress=False)
    other = experiment("onion-sim", runs=2, sessions=1, methods=("rimeo",), noise=0.1)
    with pytest.raises(ShardMismatchError, match="noise 0.3 vs 0.1"):
        execute([Cell(other, tmp_path)], task=_never, progress=False)
    # more runs of the same configuration: runs 0 and 1 are reused
    more = experiment("onion-sim", runs=3, sessions=1, methods=("rimeo",))
    assert len(execute([Cell(more, tmp_path)], task=_only_run_2, progress=False)[0]) == 3
    # fresh: the old shards are discarded
    done = execute([Cell(other, tmp_path)], progress=False, fresh=True)[0]
    assert [r.config["noise"] for r in done] == [0.1, 0.1]


def _only_run_2(spec, run):
    assert run == 2, run
    return run_one(spec, run)


def test_an_unreadable_shard_is_run_again(tmp_path, caplog):
    spec = experiment("onion-sim", runs=2, sessions=1, methods=("rimeo",))
    first = run_experiment(spec, tmp_path / "a", progress=False, plots=False)
    shard_path(tmp_path / "a", 0).write_bytes(b"PK\x03\x04 truncated")
    with caplog.at_level(logging.WARNING, logger="rimeo_ppl.experiments"):
        again = run_experiment(spec, tmp_path / "a", progress=False, plots=False)
    assert "unreadable shard" in caplog.text and "running it again" in caplog.text
    assert again["methods"]["rimeo"]["lba"] == first["methods"]["rimeo"]["lba"]
    load_shard(shard_path(tmp_path / "a", 0))


def test_merge_checks_the_runs():
    spec = experiment("onion-sim", runs=2, sessions=1, methods=("rimeo",))
    parts = [run_one(spec, 1), run_one(spec, 0)]
    merged = merge(parts)  # the spec is read back from the results' config
    assert [r.run for r in merged.runs] == [0, 1] and merged.spec.config() == spec.config()
    assert merged.to_dict()["methods"] == merge(parts, spec).to_dict()["methods"]
    with pytest.raises(ValueError, match="missing \\[1\\]"):
        merge(parts[1:], spec)
    with pytest.raises(ValueError, match="duplicated \\[0\\]"):
        merge([parts[1], parts[1]], spec)
    other = experiment("onion-sim", runs=2, sessions=1, methods=("rimeo",), noise=0.1)
    with pytest.raises(ValueError, match="another configuration"):
        merge(parts, other)


def _missing_extra(spec, run):
    from rimeo_ppl.extras import MissingExtraError

    raise MissingExtraError(f"run {run} needs pip install \"rimeo_ppl[sim]\"")


def test_a_missing_extra_stops_at_once_with_its_own_error(tmp_path):
    from rimeo_ppl.extras import MissingExtraError

    spec = experiment("onion-sim", runs=3, sessions=1, methods=("rimeo",))
    with pytest.raises(MissingExtraError, match=r"run 0 needs .*rimeo_ppl\[sim\]"):
        execute([Cell(spec, tmp_path)], task=_missing_extra, progress=False)


class _Counting:
    """An executor (the interface of .executors) running tasks in this process, counting
    the tasks submitted and not yet returned."""

    slots = 2

    def __init__(self):
        from rimeo_ppl.experiments.executors import InlineExecutor

        self.inner, self.pending, self.most = InlineExecutor(), 0, 0

    def submit(self, key, fn, args):
        self.pending += 1
        self.most = max(self.most, self.pending)
        self.inner.submit(key, fn, args)

    def next_outcome(self):
        self.pending -= 1
        return self.inner.next_outcome()

    def close(self, cancel=False):
        pass


def test_an_executor_of_the_interface_gets_at_most_slots_tasks_at_once(tmp_path):
    spec = experiment("onion-sim", runs=5, sessions=1, methods=("rimeo",))
    ex = _Counting()  # (duck typing: not a subclass of Executor)
    per_run = execute([Cell(spec, tmp_path)], ex, progress=False)[0]
    assert [r.run for r in per_run] == list(range(5)) and ex.most == 2
