"""The results report: tables from result files, figures copied, the paper's numbers."""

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


def test_report_without_results(tmp_path, capsys):
    assert main(["report", "--runs-dir", str(tmp_path / "none"),
                 "--out", str(tmp_path / "r.md")]) == 0
    assert "make results" in (tmp_path / "r.md").read_text()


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
