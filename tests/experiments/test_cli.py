"""The command line's boundary (rimeo_ppl/cli.py, rimeo_ppl/experiments/cli.py): every
subcommand checks ``--out`` first (exit 2, one line on stderr); empty sweeps and empty or
partial results folders are refused; shards are keyed by their content (fuzzed)."""

from __future__ import annotations

import logging
import shutil

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import rimeo_ppl.experiments as experiments
from rimeo_ppl.cli import main
from rimeo_ppl.errors import RimeoError
from rimeo_ppl.experiments import experiment, run_experiment
from rimeo_ppl.experiments.schedule import (
    ShardMismatchError,
    finished_shards,
    load_shard,
    save_shard,
    shard_path,
)
from rimeo_ppl.experiments.sweep import run_sweep

TINY = {"runs": 3, "sessions": 1, "methods": ("rimeo",)}


def _never(*args, **kwargs):
    raise AssertionError("work started before --out was checked")


@pytest.fixture
def blocker(tmp_path):
    f = tmp_path / "file"
    f.write_text("not a folder")
    return f


def _exit(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err
    return e.value.code, err


@pytest.mark.parametrize("command", ["demo", "experiment", "sweep", "plot", "report"])
@pytest.mark.parametrize("where", ["under a file", "a file"])
def test_every_subcommand_checks_out_first(command, where, blocker, tmp_path, capsys,
                                           monkeypatch):
    monkeypatch.setattr(experiments, "run_demo", _never)
    monkeypatch.setattr("rimeo_ppl.experiments.cli.run_experiment", _never)
    monkeypatch.setattr("rimeo_ppl.experiments.sweep.run_sweep", _never)
    monkeypatch.setattr("rimeo_ppl.experiments.plots.plot_dir", _never)
    monkeypatch.setattr("rimeo_ppl.experiments.report.write_report", _never)
    out = str(blocker / "sub" if where == "under a file" else blocker)
    if command == "report" and where == "a file":
        out = str(tmp_path)  # report's --out is a file: a folder is the wrong kind
    argv = {"demo": ["demo", "--out", out],
            "experiment": ["experiment", "onion-sim", "--out", out, "--no-progress"],
            "sweep": ["sweep", "onion-sim", "--grid", "noise=0.1,0.2", "--out", out],
            "plot": ["plot", str(tmp_path), "--out", out],
            "report": ["report", "--runs-dir", str(tmp_path), "--out", out]}[command]
    code, err = _exit(argv, capsys)
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"rimeo {command}: error: "), err
    assert str(blocker if command != "report" or where != "a file" else tmp_path) in err
    assert "Traceback" not in err


def test_an_empty_sweep_is_refused_before_any_folder(tmp_path):
    spec = experiment("onion-sim", **TINY)
    for grid in ([("noise", ())], [], [("noise", (0.1,)), ("seed", [])]):
        with pytest.raises(ValueError, match="empty"):
            run_sweep(spec, grid, tmp_path / "s", progress=False)
    assert not (tmp_path / "s").exists()


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished tiny experiment (3 runs): results and shards."""
    out = tmp_path_factory.mktemp("exp") / "onion-sim"
    spec = experiment("onion-sim", **TINY)
    results = run_experiment(spec, out, progress=False, plots=False)
    return spec, out, results


def test_plot_refuses_empty_and_partial_results_folders(finished, tmp_path, capsys):
    _, out, _ = finished
    header_only = tmp_path / "header"
    header_only.mkdir()
    first = (out / "results.csv").read_text().splitlines()[0]
    (header_only / "results.csv").write_text(first + "\n")
    shutil.copy(out / "runs.npz", header_only / "runs.npz")
    code, err = _exit(["plot", str(header_only)], capsys)
    assert code == 1 and "no rows" in err and "Traceback" not in err
    partial = tmp_path / "partial"
    partial.mkdir()
    shutil.copy(out / "results.csv", partial / "results.csv")
    code, err = _exit(["plot", str(partial)], capsys)
    assert code == 1 and "runs.npz: missing" in err
    assert not list(partial.glob("*.png")) and not list(header_only.glob("*.png"))


def test_a_shard_under_another_runs_name_is_run_again_not_merged_twice(finished, tmp_path,
                                                                       caplog):
    spec, out, results = finished
    folder = tmp_path / "copy"
    shutil.copytree(out, folder)
    shutil.copy(shard_path(folder, 0), shard_path(folder, 2))  # run 0 named run-00002
    with caplog.at_level(logging.WARNING, logger="rimeo_ppl.experiments"):
        again = run_experiment(spec, folder, progress=False, plots=False)
    assert "holds run 0, not run 2" in caplog.text
    assert load_shard(shard_path(folder, 2)).run == 2  # rerun and overwritten
    assert again["methods"]["rimeo"]["lba"] == results["methods"]["rimeo"]["lba"]


SHARD_DAMAGE = ["copy over", "delete", "truncate", "garbage", "other config", "extra file",
                "swap"]


@settings(max_examples=30, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(SHARD_DAMAGE), a=st.integers(0, 2), b=st.integers(0, 2),
       cut=st.integers(0, 400))
def test_shard_folders_fuzz(finished, tmp_path_factory, kind, a, b, cut):
    """Whatever happened to the shards: each finished run is the shard of that run, once;
    the rest are run again (or the folder is refused as another configuration's)."""
    spec, out, _ = finished
    folder = tmp_path_factory.mktemp("shards")
    shutil.copytree(out / "runs", folder / "runs")
    pa, pb = shard_path(folder, a), shard_path(folder, b)
    if kind == "copy over" and a != b:
        shutil.copy(pa, pb)
    elif kind == "swap":
        da, db = pa.read_bytes(), pb.read_bytes()
        pa.write_bytes(db)
        pb.write_bytes(da)
    elif kind == "delete":
        pa.unlink()
    elif kind == "truncate":
        raw = pa.read_bytes()
        pa.write_bytes(raw[: min(cut, len(raw) - 1)])
    elif kind == "garbage":
        pa.write_bytes(bytes(np.random.default_rng(cut).integers(0, 256, cut + 1,
                                                                  dtype=np.uint8)))
    elif kind == "other config":
        res = load_shard(pa)
        res.config = {**res.config, "noise": 0.05}
        save_shard(folder, res)
    elif kind == "extra file":
        shutil.copy(pa, shard_path(folder, 7))  # beyond spec.runs: ignored
    try:
        done = finished_shards(folder, spec)
    except ShardMismatchError as exc:
        assert kind == "other config" and isinstance(exc, RimeoError)
        return
    assert set(done) <= set(range(spec.runs))
    assert all(res.run == r for r, res in done.items())  # keyed by content
    kept = {r for r in range(spec.runs)
            if shard_path(folder, r).exists() and _reads_as(folder, r)}
    assert set(done) == kept  # nothing silently dropped either


def _reads_as(folder, run):
    try:
        return load_shard(shard_path(folder, run)).run == run
    except RimeoError:
        return False
