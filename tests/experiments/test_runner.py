"""Experiment runner and CLI: a tiny onion-sim end to end (schema, figures, table)."""

import json

import pytest

from rimeo_ppl.cli import main
from rimeo_ppl.experiments import EXPERIMENTS, experiment, format_summary, run_experiment


def test_named_experiments_match_the_paper():
    spec = EXPERIMENTS["onion-sim"]
    assert (spec.runs, spec.sessions, spec.trajectories, spec.length) == (50, 20, 2, 3)
    assert spec.noise == 0.3
    assert experiment("onion-sim", runs=3, sessions=None).runs == 3
    assert experiment("onion-sim", runs=3).sessions == 20
    with pytest.raises(KeyError, match="unknown experiment"):
        experiment("nope")


def test_run_experiment_writes_results_and_figures(tmp_path):
    spec = experiment("onion-sim", runs=2, sessions=3)
    res = run_experiment(spec, tmp_path, jobs=1, progress=False)
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk["experiment"] == "onion-sim"
    assert on_disk["config"]["runs"] == 2 and on_disk["config"]["sessions"] == 3
    assert set(on_disk["methods"]) == set(spec.methods)
    for m, rec in on_disk["methods"].items():
        for key in ("kl", "lba", "seconds", "log_likelihood"):
            assert len(rec[key]) == 2 and all(len(run) == 3 for run in rec[key]), (m, key)
        assert all(0.0 <= v <= 1.0 for run in rec["lba"] for v in run)
        assert all(v >= 0.0 for run in rec["kl"] for v in run)
    # every method saw the same data: identical first-session LBA is not required, but the
    # runs differ from each other (different seeds)
    assert res["methods"]["rimeo"]["kl"][0] != res["methods"]["rimeo"]["kl"][1]
    for name in ("kl.png", "lba.png"):
        data = (tmp_path / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    table = format_summary(res)
    assert "rimeo" in table and "rifom" in table and "final KL" in table


def test_runs_are_reproducible(tmp_path):
    spec = experiment("onion-sim", runs=1, sessions=2, methods=("rimeo",))
    a = run_experiment(spec, None, progress=False)
    b = run_experiment(spec, None, progress=False)
    assert a["methods"]["rimeo"]["kl"] == b["methods"]["rimeo"]["kl"]
    assert a["methods"]["rimeo"]["lba"] == b["methods"]["rimeo"]["lba"]


def test_cli_experiment(tmp_path, capsys):
    rc = main(["experiment", "onion-sim", "--runs", "1", "--sessions", "2",
               "--methods", "rimeo,rifom", "--out", str(tmp_path), "--no-progress"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "final LBA" in out and str(tmp_path) in out
    assert (tmp_path / "results.json").exists()


def test_cli_rejects_unknown_method(capsys):
    with pytest.raises(SystemExit):
        main(["experiment", "onion-sim", "--methods", "rimeo,nope"])
    assert "unknown method" in capsys.readouterr().err


def test_every_method_runs_through_the_runner(tmp_path):
    from rimeo_ppl.learners import METHODS

    spec = experiment("onion-sim", runs=1, sessions=2, methods=tuple(METHODS))
    res = run_experiment(spec, None, progress=False)
    assert set(res["methods"]) == set(METHODS)
    # given the true model: KL 0 up to the metric's clipping of p = 1 to 1 - 1e-6
    assert all(v < 1e-4 for v in res["methods"]["robust-oracle"]["kl"][0])
    assert res["methods"]["mlirl"]["kl"] is None  # learns no observation model
