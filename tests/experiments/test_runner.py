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
        with_model = m != "mlirl"  # the noise-blind baseline has no P*, hence no KL
        for key in ("kl", "lba", "seconds", "log_likelihood") if with_model else (
                "lba", "seconds", "log_likelihood"):
            assert len(rec[key]) == 2 and all(len(run) == 3 for run in rec[key]), (m, key)
        assert all(0.0 <= v <= 1.0 for run in rec["lba"] for v in run)
        if with_model:
            assert all(v >= 0.0 for run in rec["kl"] for v in run)
        else:
            assert rec["kl"] is None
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


# ---------------------------------------------------------------------- result files
def test_tidy_csv_and_runs_npz_hold_every_value(tmp_path):
    import csv

    import numpy as np

    spec = experiment("onion-sim", runs=2, sessions=3, methods=("rimeo", "mlirl"))
    res = run_experiment(spec, tmp_path, progress=False, plots=False)
    with open(tmp_path / "results.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["experiment", "method", "run", "session", "metric", "value"]
    got = {(r["method"], int(r["run"]), int(r["session"]), r["metric"]): float(r["value"])
           for r in rows}
    expected = {(m, r, s + 1, k): v for m, rec in res["methods"].items()
                for k in ("kl", "lba", "seconds", "log_likelihood") if rec[k] is not None
                for r, run in enumerate(rec[k]) for s, v in enumerate(run)}
    assert got == expected  # exact: repr round-trips floats
    assert not any(k[0] == "mlirl" and k[3] == "kl" for k in got)  # no observation model
    z = np.load(tmp_path / "runs.npz")
    K = z["reward_feature_names"].shape[0]
    M = z["obs_feature_names"].shape[0]
    assert z["rimeo.theta"].shape == (2, 3, K) and z["rimeo.reliability"].shape == (2, 3, M)
    assert z["mlirl.theta"].shape == (2, 3, K) and "mlirl.reliability" not in z.files
    assert z["rimeo.policy"].shape == (2, 19, 5) and z["true_reliability"].shape == (2, M)
    assert json.loads(str(z["config"]))["name"] == "onion-sim"


def test_runs_npz_matches_a_learner_fed_the_same_sessions(tmp_path):
    """An independent replay: the run's data stream into a fresh learner gives the stored
    theta, P* and final policy."""
    import numpy as np
    import torch

    import rimeo_ppl.domains.onion_sorting as onion
    from rimeo_ppl.learners import make_learner

    spec = experiment("onion-sim", runs=2, sessions=2, methods=("rimeo",), seed=5)
    run_experiment(spec, tmp_path, progress=False, plots=False)
    z = np.load(tmp_path / "runs.npz")
    run = 1
    gen = torch.Generator().manual_seed(10_007 * (spec.seed + run) + 17)
    learner = make_learner("rimeo", onion.mdp(), seed=spec.seed + run, horizon=spec.length)
    for i in range(spec.sessions):
        res = learner.session(onion.simulate(spec.trajectories, spec.length, spec.noise,
                                             gen)[0])
        np.testing.assert_array_equal(z["rimeo.theta"][run, i], res.theta.numpy())
        np.testing.assert_array_equal(z["rimeo.reliability"][run, i], res.reliability.numpy())
    np.testing.assert_array_equal(z["rimeo.policy"][run], res.policy.numpy())


def test_caller_threads_are_left_alone_and_progress_is_logged(caplog):
    import logging

    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with caplog.at_level(logging.INFO, logger="rimeo_ppl.experiments"):
            run_experiment(experiment("onion-sim", runs=2, sessions=1, methods=("rimeo",)),
                           None, progress=False)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    text = caplog.text
    assert "onion-sim: run 2/2 done" in text and "final lba" in text


def test_run_one_is_the_unit_of_work():
    from rimeo_ppl.experiments import run_one
    from rimeo_ppl.experiments.results import collect_results

    spec = experiment("onion-sim", runs=3, sessions=2, methods=("rimeo",))
    parts = [run_one(spec, r) for r in (2, 0, 1)]  # any order, e.g. from shards
    merged = collect_results(spec, parts)
    whole = run_experiment(spec, None, progress=False)
    assert merged["methods"]["rimeo"]["lba"] == whole["methods"]["rimeo"]["lba"]
    assert merged["methods"]["rimeo"]["kl"] == whole["methods"]["rimeo"]["kl"]


def test_a_converted_environment_runs_as_a_domain(tmp_path):
    gym = pytest.importorskip("gymnasium")
    import numpy as np

    from rimeo_ppl.experiments import ExperimentSpec
    from rimeo_ppl.interop import from_gymnasium

    prob = from_gymnasium(gym.make("FrozenLake-v1", is_slippery=False), initial="uniform",
                          noisy_features=["state_bit0", "state_bit1"])
    spec = ExperimentSpec(name="frozenlake-4x4", domain=prob, methods=("rimeo", "rifom"),
                          runs=2, sessions=2, trajectories=3, length=6, noise=0.1)
    res = run_experiment(spec, tmp_path, jobs=2, progress=False)
    assert res["config"]["domain"] == prob.name
    assert np.load(tmp_path / "runs.npz")["rimeo.policy"].shape == (2, 16, 4)
    assert {"lba.png", "kl.png", "reliability.png"} <= {p.name for p in tmp_path.iterdir()}


# ---------------------------------------------------------------------- CLI
def test_cli_version_and_help_show_every_default(capsys):
    from rimeo_ppl import __version__
    from rimeo_ppl.cli import build_parser

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and __version__ in capsys.readouterr().out
    parser = build_parser()
    subs = next(a for a in parser._actions if a.dest == "command").choices
    for name, sub in subs.items():
        for action in sub._actions:
            if action.dest in ("help", "func", "parser"):
                continue
            assert action.help, (name, action.dest)
            if action.option_strings:  # flags, not positionals
                assert "default" in action.help, (name, action.dest)


@pytest.mark.parametrize("args,message", [
    (["--noise", "1.5"], "flip probability in [0, 0.5]"),
    (["--noise", "nan"], "flip probability in [0, 0.5]"),
    (["--noise", "-0.1"], "flip probability in [0, 0.5]"),
    (["--noise", "x"], "expected a number"),
    (["--seed", "-1"], "non-negative integer"),
    (["--runs", "0"], "positive integer"),
    (["--jobs", "two"], "positive integer"),
    (["--option", "nope=1"], "not an option of"),
    (["--option", "irl_l2"], "KEY=VALUE"),
    (["--option", "confidence_scale=\"abc\""], "expects a float"),
    (["--option", "airl:lr=0.1"], "not among the selected methods"),
])
def test_cli_rejects_bad_values_before_running(args, message, capsys):
    with pytest.raises(SystemExit) as e:
        main(["experiment", "onion-sim", *args])
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_cli_learner_options_reach_the_learners(tmp_path):
    rc = main(["experiment", "onion-sim", "--runs", "1", "--sessions", "1", "--methods",
               "rimeo,mlirl", "--option", "rimeo:irl_l2=0.2", "--option", "l2=0.3",
               "--out", str(tmp_path), "--no-progress"])
    assert rc == 0
    cfg = json.loads((tmp_path / "results.json").read_text())["config"]
    assert cfg["method_options"] == {"rimeo": {"irl_l2": 0.2}, "mlirl": {"l2": 0.3}}


def test_cli_plot_redraws_from_the_files(tmp_path, capsys):
    spec = experiment("onion-sim", runs=2, sessions=2, methods=("rimeo", "rifom"))
    run_experiment(spec, tmp_path / "res", progress=False, plots=False)
    (tmp_path / "res" / "results.json").unlink()  # the csv and npz suffice
    assert main(["plot", str(tmp_path / "res"), "--out", str(tmp_path / "figs")]) == 0
    assert {p.name for p in (tmp_path / "figs").iterdir()} == {"lba.png", "kl.png",
                                                               "reliability.png"}
    (tmp_path / "res" / "results.csv").write_text("experiment,method\nbroken\n")
    with pytest.raises(SystemExit) as e:
        main(["plot", str(tmp_path / "res")])
    assert e.value.code == 1 and "results.csv" in capsys.readouterr().err


# ---------------------------------------------------------------------- labelled steps
def test_cli_labelled_steps_reach_calibrate_and_key_the_runs(tmp_path, capsys):
    """``--labelled 2`` end to end: the learner is calibrated on the problem's 2 labelled
    trajectories (its ``labelled``, on a seed no run's data uses; replayed here), the
    count is in the files and the summary, and unlabelled runs are refused in the same
    folder."""
    import numpy as np
    import torch

    import rimeo_ppl.domains.onion_sorting as onion
    from rimeo_ppl.learners import make_learner

    out = tmp_path / "lab"
    argv = ["experiment", "onion-sim", "--runs", "2", "--sessions", "2", "--methods",
            "rimeo-ml", "--out", str(out), "--no-progress"]
    assert main(argv + ["--labelled", "2"]) == 0
    assert "2 labelled" in capsys.readouterr().out
    assert json.loads((out / "results.json").read_text())["config"]["labelled"] == 2
    z = np.load(out / "runs.npz")
    assert json.loads(str(z["config"]))["labelled"] == 2
    spec = experiment("onion-sim", sessions=2)
    run = 1
    noisy, truth = onion.problem().labelled(2, run, data="sim", length=spec.length,
                                            noise=spec.noise)
    gen = torch.Generator().manual_seed(10_007 * run + 17)
    stream = [onion.simulate(spec.trajectories, spec.length, spec.noise, gen)[0]
              for _ in range(spec.sessions)]
    for calibrated in (True, False):
        learner = make_learner("rimeo-ml", onion.mdp(), seed=run, horizon=spec.length)
        if calibrated:
            learner.calibrate(noisy, truth)
        thetas = [learner.session(data).theta.numpy() for data in stream]
        same = all(np.array_equal(a, b) for a, b in zip(z["rimeo-ml.theta"][run], thetas))
        assert same is calibrated  # the labels moved the result, and exactly so
    with pytest.raises(SystemExit) as e:  # no labels: another configuration
        main(argv)
    assert e.value.code == 2 and "labelled" in capsys.readouterr().err
    from rimeo_ppl.experiments.report import render_report

    assert "2 labelled trajectories given to calibrate first" in render_report(tmp_path)


def test_labelled_steps_come_from_the_domains_hook():
    import rimeo_ppl.domains.onion_sorting as onion
    from rimeo_ppl.experiments import ExperimentSpec, run_one

    class Domain:  # the onion domain, with its own labelled steps
        name = "onion-with-labels"
        calls = []

        def __getattr__(self, key):
            return getattr(onion, key)

        def labelled(self, count, seed, **options):
            self.calls.append((count, seed, options))
            return onion.simulate(count, 3, 0.3, seed + 999)[:2]

    spec = ExperimentSpec("hook", Domain(), ("rimeo-ml",), runs=1, sessions=1,
                          trajectories=2, length=3, seed=4, labelled=3)
    res = run_one(spec, 0)
    assert Domain.calls == [(3, 4, {"data": "sim", "length": 3, "noise": 0.3})]
    assert res.config["labelled"] == 3


def test_learners_without_calibrate_are_refused_before_any_run(tmp_path, capsys):
    from rimeo_ppl.errors import LearnerOptionError
    from rimeo_ppl.experiments import run_one

    with pytest.raises(SystemExit) as e:
        main(["experiment", "onion-sim", "--methods", "rimeo,rimeo-ml", "--labelled", "2",
              "--out", str(tmp_path / "x"), "--no-progress"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "rimeo " in err and "labelled" in err and "calibrate" in err
    assert not (tmp_path / "x").exists()  # refused before the output folder was made
    spec = experiment("onion-sim", runs=1, sessions=1, methods=("mlirl",), labelled=1)
    with pytest.raises(LearnerOptionError, match="mlirl.*calibrate"):
        run_one(spec, 0)
    with pytest.raises(LearnerOptionError, match="labelled"):
        run_one(experiment("onion-sim", methods=("rimeo-ml",), labelled=-1), 0)
