"""rimeo sweep: grid parsing, cells, one folder per cell, the merged table (checked against
the cells' own tables), the figures' points (against numpy on results.json), resuming."""

import csv
import json
import logging

import numpy as np
import pytest
from scipy import stats

from rimeo_ppl.cli import main
from rimeo_ppl.experiments import experiment
from rimeo_ppl.experiments.grid import cell_folder, grid_cells, parse_grid, split_values
from rimeo_ppl.experiments.plots import plot_sweep, sweep_bands
from rimeo_ppl.experiments.results import read_sweep_csv
from rimeo_ppl.experiments.sweep import run_sweep

BASE = {"runs": 2, "sessions": 2, "methods": ("rimeo", "mlirl")}
GRID = [("noise", (0.1, 0.3)), ("option.confidence_scale", (0.25, 0.5))]


def test_parse_grid():
    assert split_values('0, 0.1,[1, 2],"a,b"') == ["0", "0.1", "[1, 2]", '"a,b"']
    assert parse_grid("noise=0,0.1,0.3") == ("noise", (0, 0.1, 0.3))
    assert parse_grid("option.rimeo:targets=[1,2],[3,4]") == (
        "option.rimeo:targets", ([1, 2], [3, 4]))
    assert parse_grid("option.sampler=exact,ffbs") == ("option.sampler", ("exact", "ffbs"))
    for bad, msg in (("noise", "KEY=V1"), ("nope=1,2", "cannot sweep"),
                     ("noise=0.1,", "empty value"), ("noise=0.1,0.1", "repeated"),
                     ("option.1x=2", "not an option name")):
        with pytest.raises(ValueError, match=msg):
            parse_grid(bad)


def test_grid_cells_are_the_cartesian_product_with_options_applied(tmp_path):
    base = experiment("onion-sim", **BASE)
    cells = grid_cells(base, GRID, tmp_path, options=[("mlirl", "l2", 0.2)])
    assert [c.params for c in cells] == [
        {"noise": n, "option.confidence_scale": s} for n in (0.1, 0.3) for s in (0.25, 0.5)]
    c = cells[1]
    assert c.spec.noise == 0.1 and c.spec.runs == 2
    # confidence_scale goes to the methods that have it (mlirl has not); --option stays
    assert c.spec.method_options == {"rimeo": {"confidence_scale": 0.5},
                                     "mlirl": {"l2": 0.2}}
    assert c.out == tmp_path / "cells" / "noise=0.1,option.confidence_scale=0.5"
    assert cell_folder({"option.rimeo:x": "a/b"}) == "option.rimeo_x=a_b"
    one = grid_cells(base, [("option.rimeo:irl_l2", (0.1,))], None)[0]
    assert one.spec.method_options == {"rimeo": {"irl_l2": 0.1}}
    with pytest.raises(ValueError, match="not an option of"):
        grid_cells(base, [("option.nope", (1,))], None)
    with pytest.raises(ValueError, match="twice"):
        grid_cells(base, [("noise", (0.1,)), ("noise", (0.2,))], None)


def _read(path):
    with open(path, newline="") as fh:
        return list(csv.reader(fh))


def test_sweep_writes_cells_merged_table_and_figures_and_resumes(tmp_path, caplog, capsys):
    base = experiment("onion-sim", **BASE)
    out = tmp_path / "sweep"
    res = run_sweep(base, GRID, out, progress=True)
    bar = capsys.readouterr().err
    assert "sweep onion-sim" in bar and "8/8" in bar  # one bar over cells and runs
    info = json.loads((out / "sweep.json").read_text())
    assert info["grid"] == {"noise": [0.1, 0.3], "option.confidence_scale": [0.25, 0.5]}
    assert len(res["cells"]) == 4 and set(res["cells"][0]["summary"]) == {"rimeo", "mlirl"}
    # the merged table is every cell's own table with the cell's parameters
    rows = _read(out / "results.csv")
    assert rows[0] == ["experiment", "noise", "option.confidence_scale", "method", "run",
                       "session", "metric", "value"]
    expected = []
    for cell in info["cells"]:
        folder = out / cell["folder"]
        assert (folder / "lba.png").exists() and len(list((folder / "runs").iterdir())) == 2
        vals = [json.dumps(cell["params"][k]) for k in ("noise", "option.confidence_scale")]
        expected += [[r[0], *vals, *r[1:]] for r in _read(folder / "results.csv")[1:]]
    assert rows[1:] == expected
    cfg = json.loads((out / info["cells"][3]["folder"] / "results.json").read_text())
    assert cfg["config"]["noise"] == 0.3
    assert cfg["config"]["method_options"] == {"rimeo": {"confidence_scale": 0.5}}
    names = {p.name for p in out.iterdir()}
    assert {"final_lba_vs_noise.png", "final_kl_vs_noise.png",
            "final_lba_vs_option.confidence_scale.png"} <= names
    # the figure's points: the final session of each run, mean and Student-t 95% CI
    keys, cols = read_sweep_csv(out / "results.csv")
    pts = sweep_bands(cols, keys, "noise", "lba")
    p = next(q for q in pts if q["method"] == "rimeo" and q["x"] == 0.3
             and q["others"] == {"option.confidence_scale": "0.25"})
    lba = np.array([r[-1] for r in json.loads(
        (out / info["cells"][2]["folder"] / "results.json").read_text()
    )["methods"]["rimeo"]["lba"]])
    half = stats.t.ppf(0.975, 1) * lba.std(ddof=1) / np.sqrt(2)
    assert p["n"] == 2 and p["mean"] == pytest.approx(lba.mean(), abs=1e-12)
    assert p["lo"] == pytest.approx(max(lba.mean() - half, 0.0), abs=1e-12)
    assert p["hi"] == pytest.approx(min(lba.mean() + half, 1.0), abs=1e-12)
    # resumable as a whole: a grid with one more noise runs only the new cell's runs
    table = (out / "results.csv").read_bytes()
    with caplog.at_level(logging.INFO, logger="rimeo_ppl.experiments"):
        run_sweep(base, [("noise", (0.1, 0.3, 0.2)), GRID[1]], out, progress=False,
                  plots=False)
    assert "resuming: 8 of 12 runs already finished" in caplog.text
    rows = _read(out / "results.csv")
    assert len(rows) - 1 == 3 * (len(table.splitlines()) - 1) // 2
    assert plot_sweep(out)  # redrawn from results.csv alone


def test_cli_sweep(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["sweep", "onion-sim", "--grid", "noise=0.1,0.3", "--runs", "1",
                 "--sessions", "1", "--methods", "rimeo", "--out", str(out),
                 "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "noise=0.1:" in text and "noise=0.3:" in text and "final LBA" in text
    assert main(["plot", str(out)]) == 0
    assert "final_lba_vs_noise.png" in capsys.readouterr().out


@pytest.mark.parametrize("args,message", [
    (["--grid", "nope=1"], "cannot sweep"),
    (["--grid", "noise=0.9"], "flip probability"),
    (["--grid", "sessions=0,1"], "positive integer"),
    (["--grid", "option.nope=1,2"], "not an option of"),
    (["--grid", "option.confidence_scale=\"x\""], "expects a float"),
    (["--grid", "noise=0.1", "--executor", "local", "--address", "auto"],
     "--executor ray only"),
])
def test_cli_sweep_rejects_bad_grids_before_running(args, message, capsys):
    with pytest.raises(SystemExit) as e:
        main(["sweep", "onion-sim", "--methods", "rimeo", *args])
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_a_sweep_over_labelled_steps(tmp_path, capsys):
    out = tmp_path / "sw"
    assert main(["sweep", "onion-sim", "--grid", "labelled=0,2", "--methods", "rimeo-ml",
                 "--runs", "1", "--sessions", "1", "--out", str(out), "--no-progress"]) == 0
    cfg = {c: json.loads((out / "cells" / c / "results.json").read_text())["config"]
           for c in ("labelled=0", "labelled=2")}
    assert "labelled" not in cfg["labelled=0"] and cfg["labelled=2"]["labelled"] == 2
    with pytest.raises(SystemExit) as e:  # rimeo takes no labelled steps
        main(["sweep", "onion-sim", "--grid", "labelled=0,2", "--methods", "rimeo",
              "--out", str(tmp_path / "no")])
    assert e.value.code == 2 and "labelled=2" in capsys.readouterr().err
