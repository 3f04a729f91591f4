"""The recorded-PyBullet experiments at tiny size: onion-pybullet, patrol-pybullet (breach
success rate), onion-sorting (sorting.json / sorting.csv)."""

import csv
import json

import pytest

from rimeo_ppl.cli import main
from rimeo_ppl.experiments import EXPERIMENTS, experiment, format_summary, run_experiment
from rimeo_ppl.experiments.summary import sorting_table

TINY_SORTING = {"collections": 1, "onions_per_collection": 2, "blemished": 1}


@pytest.fixture(autouse=True)
def _cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("RIMEO_CACHE", str(tmp_path_factory.getbasetemp() / "recorded"))


def _check_schema(on_disk, spec, runs=1, sessions=2):
    assert on_disk["experiment"] == spec.name
    assert on_disk["config"]["data"] == "recorded"
    assert on_disk["config"]["evaluate"] == spec.evaluate
    assert set(on_disk["methods"]) == set(spec.methods)
    for m, rec in on_disk["methods"].items():
        for key in ("lba", "seconds", "log_likelihood"):
            assert len(rec[key]) == runs and all(len(r) == sessions for r in rec[key]), (m, key)
        assert all(0.0 <= v <= 1.0 for r in rec["lba"] for v in r)
        if m in ("rimeo", "rifom", "rimeo-ml"):
            assert len(rec["kl"]) == runs
        else:
            assert rec["kl"] is None


def test_paper_settings():
    for name in ("onion-pybullet", "onion-sorting"):
        spec = EXPERIMENTS[name]
        assert (spec.sessions, spec.trajectories, spec.length, spec.data) == (20, 2, 3,
                                                                            "recorded")
    assert EXPERIMENTS["onion-pybullet"].runs == 10
    assert set(EXPERIMENTS["onion-pybullet"].methods) == {"rimeo", "rifom", "rimeo-ml", "mlirl",
                                                          "airl", "i2rl"}
    assert EXPERIMENTS["onion-sorting"].evaluate == "sorting"
    assert EXPERIMENTS["patrol-pybullet"].evaluate == "breach"
    assert EXPERIMENTS["onion-pybullet"].evaluate is None


def test_onion_pybullet(tmp_path):
    spec = experiment("onion-pybullet", runs=1, sessions=2)
    res = run_experiment(spec, tmp_path, progress=False)
    on_disk = json.loads((tmp_path / "results.json").read_text())
    _check_schema(on_disk, spec)
    assert "expert" not in on_disk
    assert all("sorting" not in r and "breach_success_rate" not in r
               for r in on_disk["methods"].values())
    assert (tmp_path / "lba.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not (tmp_path / "sorting.json").exists()
    table = format_summary(res)
    assert "final LBA" in table and "breach" not in table and "sorting" not in table


def test_patrol_pybullet_breach(tmp_path):
    spec = experiment("patrol-pybullet", runs=1, sessions=2, methods=("rimeo", "mlirl"),
                      evaluate_options={"trials": 4})
    res = run_experiment(spec, tmp_path, progress=False, plots=False)
    on_disk = json.loads((tmp_path / "results.json").read_text())
    _check_schema(on_disk, spec)
    for m, rec in on_disk["methods"].items():
        rates = rec["breach_success_rate"]
        assert len(rates) == 1 and 0.0 <= rates[0] <= 1.0, m
        b = rec["breach"][0]
        assert b["trials"] == 4 and b["successes"] + b["detections"] + b["timeouts"] == 4
        assert rates[0] == b["successes"] / 4
    # the expert's own policy as the prediction: every breach succeeds (sim.py docstring)
    assert on_disk["expert"]["breach_success_rate"] == [1.0]
    table = format_summary(res)
    assert "breach" in table and "expert" in table


def test_onion_sorting_table(tmp_path):
    spec = experiment("onion-sorting", runs=1, sessions=2, methods=("rimeo", "rifom"),
                      evaluate_options=TINY_SORTING)
    res = run_experiment(spec, tmp_path, progress=False, plots=False)
    on_disk = json.loads((tmp_path / "results.json").read_text())
    _check_schema(on_disk, spec)
    for who in ("rimeo", "rifom"):
        (row,) = on_disk["methods"][who]["sorting"]
        assert row["TP"] + row["FP"] + row["TN"] + row["FN"] == 2
    sorting = json.loads((tmp_path / "sorting.json").read_text())
    assert sorting["runs"] == 1
    assert list(sorting["rows"]) == ["rimeo", "rifom", "expert"]
    assert sorting["rows"] == sorting_table(res)
    with open(tmp_path / "sorting.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["method"] for r in rows] == ["rimeo", "rifom", "expert"]
    for r in rows:
        t = sorting["rows"][r["method"]]
        for c in ("TP", "FP", "TN", "FN"):
            assert int(r[c]) == t[c]
        tp, fp, fn = t["TP"], t["FP"], t["FN"]
        assert float(r["precision"]) == pytest.approx(tp / (tp + fp) if tp + fp else 0.0,
                                                      abs=1e-4)
        assert float(r["recall"]) == pytest.approx(tp / (tp + fn) if tp + fn else 0.0,
                                                   abs=1e-4)
    expert = sorting["rows"]["expert"]
    assert expert["TP"] + expert["FP"] + expert["TN"] + expert["FN"] == 2
    table = format_summary(res)
    assert "precision" in table and "expert" in table


def test_sorting_table_pools_runs():
    runs = [{"TP": 2, "FP": 1, "TN": 1, "FN": 0}, {"TP": 0, "FP": 0, "TN": 2, "FN": 2}]
    res = {"methods": {"m": {"sorting": runs}}, "expert": {}}
    assert sorting_table(res) == {"m": {"TP": 2, "FP": 1, "TN": 3, "FN": 2,
                                        "precision": 2 / 3, "recall": 0.5}}


def test_cli_patrol_pybullet(tmp_path, capsys):
    rc = main(["experiment", "patrol-pybullet", "--runs", "1", "--sessions", "2",
               "--methods", "i2rl", "--out", str(tmp_path), "--no-progress"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "breach" in out
    rec = json.loads((tmp_path / "results.json").read_text())["methods"]["i2rl"]
    assert len(rec["breach_success_rate"]) == 1
