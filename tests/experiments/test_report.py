"""The results report: tables from result files, figures copied, the paper's numbers."""

import pytest

from rimeo_ppl.cli import main
from rimeo_ppl.experiments import experiment, run_experiment
from rimeo_ppl.experiments.report import write_report


def test_report_from_result_files(tmp_path):
    runs = tmp_path / "runs"
    spec = experiment("onion-sim", runs=2, sessions=2, methods=("rimeo", "rifom"))
    run_experiment(spec, runs / "onion-sim", progress=False)
    out = write_report(runs, tmp_path / "docs" / "results.md")
    text = out.read_text()
    assert "## onion-sim" in text and "| rimeo |" in text and "| rifom |" in text
    assert "96.69" in text  # the paper's RIMEO time, beside ours
    assert (tmp_path / "docs" / "figures" / "onion-sim-lba.png").exists()
    assert "## patrol-sim" not in text  # only experiments that were run


def test_report_refuses_an_empty_report(tmp_path, capsys):
    out = tmp_path / "r.md"
    out.write_text("the old report")
    with pytest.raises(SystemExit) as e:
        main(["report", "--runs-dir", str(tmp_path / "none"), "--out", str(out)])
    assert e.value.code == 1
    assert "no result files" in capsys.readouterr().err
    assert out.read_text() == "the old report"  # left unchanged


def test_report_finds_results_at_any_depth_and_names_a_corrupt_file(tmp_path, capsys):
    runs = tmp_path / "runs"
    spec = experiment("onion-sim", runs=1, sessions=1, methods=("rimeo",))
    run_experiment(spec, runs / "2024" / "seed-a" / "onion-sim", progress=False)
    run_experiment(spec, runs / "b" / "onion-sim", progress=False)
    other = experiment("onion-sim", runs=1, sessions=1, methods=("rifom",))
    other.name = "my-variant"
    run_experiment(other, runs / "mine", progress=False)
    text = write_report(runs, tmp_path / "r.md").read_text()
    assert text.count("## onion-sim (`") == 2  # two folders: told apart by their paths
    assert "## my-variant" in text and text.index("## onion-sim") < text.index("## my-var")
    assert (tmp_path / "figures" / "2024-seed-a-onion-sim-lba.png").exists()
    (runs / "b" / "onion-sim" / "results.json").write_text('{"experiment": "onion-sim",')
    out = tmp_path / "r2.md"
    with pytest.raises(SystemExit) as e:
        main(["report", "--runs-dir", str(runs), "--out", str(out)])
    err = capsys.readouterr().err
    assert e.value.code == 1 and "b/onion-sim/results.json: not valid JSON" in err
    assert "Traceback" not in err and not out.exists()


def test_report_sorting_table(tmp_path):
    import json

    d = tmp_path / "runs" / "onion-sorting"
    d.mkdir(parents=True)
    rows = {"rimeo": {"TP": 12, "FP": 1, "TN": 11, "FN": 0, "precision": 12 / 13, "recall": 1.0},
            "expert": {"TP": 11, "FP": 0, "TN": 12, "FN": 1, "precision": 1.0,
                       "recall": 11 / 12}}
    (d / "sorting.json").write_text(json.dumps({"rows": rows}))
    text = write_report(tmp_path / "runs", tmp_path / "r.md").read_text()
    assert "| rimeo | 12 | 1 | 11 | 0 | 0.923 | 1.000 |" in text
    assert "| expert | 11 | 0 | 12 | 1 | 1.000 | 0.917 |" in text


def test_report_defaults_to_next_to_the_runs_or_prints(tmp_path, monkeypatch, capsys):
    runs = tmp_path / "runs"
    spec = experiment("onion-sim", runs=2, sessions=1, methods=("rimeo",))
    run_experiment(spec, runs / "onion-sim", progress=False)
    monkeypatch.chdir(tmp_path)
    assert main(["report", "--runs-dir", "runs"]) == 0
    assert "wrote runs/results.md" in capsys.readouterr().out
    assert (runs / "results.md").exists() and (runs / "figures" / "onion-sim-lba.png").exists()
    assert not (tmp_path / "docs").exists()               # nothing under the current folder
    (runs / "results.md").unlink()
    assert main(["report", "--runs-dir", "runs", "--out", "-"]) == 0
    text = capsys.readouterr().out
    assert "## onion-sim" in text and "(runs/onion-sim/lba.png)" in text
    assert not (runs / "results.md").exists()             # printed only
    with pytest.raises(SystemExit) as e:
        main(["report", "--runs-dir", "nothing-here", "--out", "-"])
    assert e.value.code == 1 and "no result files" in capsys.readouterr().err
