"""Executors on one onion-sim sweep: speed-ups, Ray's overhead per task, kill and resume.

The same sweep (onion-sim, its three methods at the paper's 20 sessions of 2 trajectories
of length 3, ``--grid noise=0.1,0.3``, ``--runs`` runs per cell) runs, each time into a
fresh folder, on:

* ``local-1``: this process, one torch thread (the baseline);
* ``local-2``: 2 spawned worker processes;
* ``ray-1`` and ``ray-2``: Ray tasks on a local Ray instance of 2 CPUs, at most 1 / 2 in
  flight;

each executor started and its workers warmed up (they have imported torch) before the
clock starts, so the times are the sweep's own.  One JSON line per executor: the wall
seconds, the speed-up over ``local-1`` (target: ``local-2`` and ``ray-2`` at least 1.7x),
the concurrency (the runs' own seconds summed, over the wall time: how many runs were in
progress at once) with the mean seconds of a run, and the machine's load average before
and after (the machine is shared: a speed-up needs two idle cores; with both workers
busy, concurrency 2 and a speed-up below 2 mean that each run got slower).  Then:

* ``ray-overhead``: Ray's cost per task: the round trip of a task that does nothing
  (submit, run, result back, sequentially; target under 50 ms), the same for tasks kept
  2 in flight, and on the sweep the time outside the runs themselves (wall minus the
  runs' own seconds) of ``ray-1`` minus that of ``local-1``, per task (dispatch,
  serialization of the spec and the result);
* ``kill-resume``: ``rimeo sweep`` in a child process killed (SIGKILL) once a few shards
  exist, then the same command again: every cell's ``runs.npz`` and every value of the
  tables but the measured times equal those of the uninterrupted ``local-2`` sweep.

    python benchmarks/executors.py [--runs 8] [--skip-ray]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
GRID = [("noise", (0.1, 0.3))]


def _load() -> float:
    return round(os.getloadavg()[0], 2)


def _warm_task(seconds: float) -> float:
    """A worker's one-time costs (imports, the first optimizer's ``torch._dynamo``), then
    a nap so that the next warm-up task goes to another worker."""
    from rimeo_ppl.experiments import experiment, run_one

    run_one(experiment("onion-sim", runs=1, sessions=1), 0)
    time.sleep(seconds)
    return seconds


def _nothing(x):
    return x


def _warm(ex) -> None:
    """Every worker of ``ex`` started and past its imports."""
    for i in range(ex.slots):
        ex.submit(("warm", i), _warm_task, (1.0,))
    for _ in range(ex.slots):
        ex.next_outcome()


def _sweep(base, out: Path, ex) -> float:
    from rimeo_ppl.experiments.sweep import run_sweep

    t0 = time.perf_counter()
    run_sweep(base, GRID, out, executor=ex, progress=False, plots=False)
    return time.perf_counter() - t0


def _task_seconds(out: Path) -> float:
    """The runs' own seconds (measured inside each task), summed over the sweep."""
    from rimeo_ppl.experiments.schedule import load_shard

    return sum(load_shard(p).seconds for p in out.glob("cells/*/runs/run-*.npz"))


def _rows(path: Path) -> list[list[str]]:
    with open(path, newline="") as fh:
        return [r for r in csv.reader(fh) if "seconds" not in r]


def _same_sweep(a: Path, b: Path) -> bool:
    if _rows(a / "results.csv") != _rows(b / "results.csv"):
        return False
    for cell in sorted((a / "cells").iterdir()):
        za, zb = np.load(cell / "runs.npz"), np.load(b / "cells" / cell.name / "runs.npz")
        if sorted(za.files) != sorted(zb.files) or not all(
                np.array_equal(za[k], zb[k]) for k in za.files):
            return False
        if _rows(cell / "results.csv") != _rows(b / "cells" / cell.name / "results.csv"):
            return False
    return True


def _kill_and_resume(runs: int, reference: Path, tmp: Path) -> dict:
    out = tmp / "killed"
    cmd = [sys.executable, "-m", "rimeo_ppl", "sweep", "onion-sim", "--grid",
           "noise=0.1,0.3", "--runs", str(runs), "--no-progress", "--out", str(out)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    want = max(1, runs // 2)
    while proc.poll() is None:
        if len(list(out.glob("cells/*/runs/run-*.npz"))) >= want:
            os.killpg(proc.pid, signal.SIGKILL)
            break
        time.sleep(0.02)
    proc.wait()
    at_kill = len(list(out.glob("cells/*/runs/run-*.npz")))
    killed = proc.returncode == -signal.SIGKILL
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, timeout=3600)
    return {"bench": "kill-resume", "killed": killed, "shards_at_kill": at_kill,
            "tasks": 2 * runs, "resumed_rc": done.returncode,
            "equal_to_uninterrupted": done.returncode == 0 and _same_sweep(out, reference)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=8, help="runs per cell (default: 8)")
    ap.add_argument("--skip-ray", action="store_true", help="local executors only")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)  # this process is the benchmark's: the workers' setting

    from rimeo_ppl.experiments import experiment
    from rimeo_ppl.experiments.executors import InlineExecutor, ProcessExecutor

    base = experiment("onion-sim", runs=args.runs)
    tasks = args.runs * len(GRID[0][1])
    tmp = Path(tempfile.mkdtemp(prefix="rimeo-bench-executors-"))
    from rimeo_ppl.experiments.runner import run_one

    run_one(experiment("onion-sim", runs=1, sessions=1), 0)  # imports, outside the clock
    times: dict[str, float] = {}
    busy: dict[str, float] = {}

    def report(name: str, ex, **extra) -> None:
        before = _load()
        times[name] = _sweep(base, tmp / name, ex)
        busy[name] = _task_seconds(tmp / name)
        row = {"bench": "executor-sweep", "executor": name, "tasks": tasks,
               "wall_seconds": round(times[name], 3),
               "speedup_vs_local_1": round(times["local-1"] / times[name], 3),
               # runs in progress at once, on average (2: the executor kept both workers
               # busy; a speed-up below 2 then means slower runs, i.e. busy cores)
               "concurrency": round(busy[name] / times[name], 3),
               "run_seconds_mean": round(busy[name] / tasks, 3),
               "load_before": before, "load_after": _load(), **extra}
        print(json.dumps(row), flush=True)

    report("local-1", InlineExecutor())
    with ProcessExecutor(2) as ex:
        _warm(ex)
        report("local-2", ex, target_speedup=1.7)
    if not args.skip_ray:
        import ray

        from rimeo_ppl.experiments.executors import RayExecutor

        ray.init(address="local", num_cpus=2, include_dashboard=False,
                 configure_logging=False,
                 log_to_driver=False, runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}})
        try:
            ex = RayExecutor(max_in_flight=2)
            _warm(ex)
            report("ray-2", ex, target_speedup=1.7)
            ex1 = RayExecutor(max_in_flight=1)
            report("ray-1", ex1)
            print(json.dumps({"bench": "executor-sweep", "executor": "ray-2 vs ray-1",
                              "speedup": round(times["ray-1"] / times["ray-2"], 3)}),
                  flush=True)
            n = 200
            t0 = time.perf_counter()
            for i in range(n):
                ex1.submit(i, _nothing, (i,))
                ex1.next_outcome()
            seq_ms = (time.perf_counter() - t0) / n * 1000
            t0 = time.perf_counter()
            for i in range(n):
                ex.submit(i, _nothing, (i,))
                if i >= 1:
                    ex.next_outcome()
            ex.next_outcome()
            pipe_ms = (time.perf_counter() - t0) / n * 1000
            print(json.dumps({
                "bench": "ray-overhead", "noop_round_trip_ms": round(seq_ms, 3),
                "noop_two_in_flight_ms_per_task": round(pipe_ms, 3),
                # the sweep's time outside the runs (dispatch, transfers, shards, merge),
                # Ray with 1 in flight minus this process alone, per task
                "sweep_ms_per_task": round(((times["ray-1"] - busy["ray-1"])
                                            - (times["local-1"] - busy["local-1"]))
                                           / tasks * 1000, 3),
                "target_ms": 50, "load": _load()}), flush=True)
        finally:
            ray.shutdown()
    print(json.dumps(_kill_and_resume(args.runs, tmp / "local-2", tmp)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
