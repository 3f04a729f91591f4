"""Executors: the same results in this process, in worker processes and on Ray tasks (a
local Ray instance of 2 CPUs started here); failures and crashed workers are outcomes."""

import os
import sys
from pathlib import Path

import pytest

from rimeo_ppl.experiments import experiment, run_experiment
from rimeo_ppl.experiments.executors import (
    InlineExecutor,
    ProcessExecutor,
    guarded,
    make_executor,
)

SPEC = {"runs": 3, "sessions": 2, "methods": ("rimeo", "mlirl")}


def _same(a, b):
    from test_schedule import assert_same_results

    assert_same_results(a, b)


def _square(x):
    return x * x


def _fail(x):
    raise ValueError(f"bad {x}")


def _import_fails(x):
    import no_such_module_anywhere  # noqa: F401


def _die(x):
    os._exit(3)  # a worker that disappears (killed, out of memory)


def _drain(ex, n):
    return {o.key: o for o in (ex.next_outcome() for _ in range(n))}


def test_guarded_reports_errors_as_text():
    assert guarded(_square, (3,))[:2] == ("ok", 9)
    status, msg, tb, _, exc, fatal = guarded(_fail, (1,))
    assert status == "error" and msg == "ValueError: bad 1" and "_fail" in tb
    assert isinstance(exc, ValueError) and not fatal
    assert guarded(_import_fails, (1,))[5] is True  # every task would fail alike


def test_inline_executor_runs_in_order_and_reports_errors():
    ex = make_executor("local", jobs=1)
    assert isinstance(ex, InlineExecutor)
    for k, fn in ((0, _square), (1, _fail), (2, _square)):
        ex.submit(k, fn, (k + 1,))
    got = [ex.next_outcome() for _ in range(3)]
    assert [o.key for o in got] == [0, 1, 2]
    assert got[0].value == 1 and got[2].value == 9 and got[1].error == "ValueError: bad 2"
    with pytest.raises(ValueError, match="--executor ray only"):
        make_executor("local", address="auto")
    with pytest.raises(ValueError, match="unknown executor"):
        make_executor("dask")


def test_process_executor_survives_a_dead_worker():
    with ProcessExecutor(1) as ex:
        ex.submit("dies", _die, (0,))
        got = _drain(ex, 1)
        assert not got["dies"].ok and "terminated abruptly" in got["dies"].error
        ex.submit("a", _square, (4,))  # a new pool for the next tasks
        ex.submit("b", _fail, (5,))
        got = _drain(ex, 2)
    assert got["a"].value == 16 and got["b"].error == "ValueError: bad 5"


def test_worker_processes_give_the_same_results(tmp_path):
    spec = experiment("onion-sim", **SPEC)
    run_experiment(spec, tmp_path / "inline", progress=False, plots=False)
    run_experiment(spec, tmp_path / "procs", jobs=2, progress=False, plots=False)
    _same(tmp_path / "inline", tmp_path / "procs")


# ---------------------------------------------------------------------- Ray
@pytest.fixture(scope="module")
def ray_2cpus(tmp_path_factory):
    """A local Ray instance with 2 CPUs, for this module only; its workers import the
    test modules (for the flaky task) through PYTHONPATH and find the flaky task's
    marker folder in RIMEO_TEST_MARKERS."""
    ray = pytest.importorskip("ray")
    markers = tmp_path_factory.mktemp("ray-markers")
    here = str(Path(__file__).resolve().parent)
    path = os.pathsep.join([here, *[p for p in sys.path if p]])
    ray.init(address="local", num_cpus=2, include_dashboard=False, configure_logging=False,
             log_to_driver=False, runtime_env={"env_vars": {
                 "PYTHONPATH": path, "OMP_NUM_THREADS": "1",
                 "RIMEO_TEST_MARKERS": str(markers)}})
    yield ray, markers
    ray.shutdown()


def test_ray_gives_the_same_results_as_local(ray_2cpus, tmp_path):
    from rimeo_ppl.experiments.executors import RayExecutor

    spec = experiment("onion-sim", **SPEC)
    run_experiment(spec, tmp_path / "local", progress=False, plots=False)
    ex = RayExecutor()  # joins the instance above
    assert ex.slots == 2 and ex.name == "ray"
    run_experiment(spec, tmp_path / "ray", executor=ex, progress=False, plots=False)
    _same(tmp_path / "local", tmp_path / "ray")
    ex.close()
    assert ray_2cpus[0].is_initialized()  # not ours to shut down


def test_ray_retries_once_then_reports(ray_2cpus, tmp_path):
    from test_schedule import _flaky_task

    from rimeo_ppl.experiments.executors import RayExecutor
    from rimeo_ppl.experiments.schedule import Cell, RunsFailedError, execute

    spec = experiment("onion-sim", runs=4, sessions=1, methods=("rimeo",))
    ex = RayExecutor()
    with pytest.raises(RunsFailedError) as e:
        execute([Cell(spec, tmp_path / "out")], ex, task=_flaky_task, progress=False)
    assert [(f.run, f.tries) for f in e.value.failures] == [(1, 2)]
    assert sorted(p.name for p in (tmp_path / "out" / "runs").iterdir()) == [
        "run-00000.npz", "run-00002.npz", "run-00003.npz"]
    ex.close()


def test_ray_missing_names_the_extra(tmp_path, monkeypatch, capsys):
    from rimeo_ppl.cli import main
    from rimeo_ppl.extras import MissingExtraError

    monkeypatch.setitem(sys.modules, "ray", None)  # as if not installed
    with pytest.raises(MissingExtraError, match=r"rimeo_ppl\[ray\]"):
        make_executor("ray")
    with pytest.raises(SystemExit) as e:
        main(["experiment", "onion-sim", "--runs", "1", "--executor", "ray", "--out",
              str(tmp_path), "--no-progress"])
    assert e.value.code == 2 and "rimeo_ppl[ray]" in capsys.readouterr().err
