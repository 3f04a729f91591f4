"""Your own problem on the command line: ``rimeo experiment gym:ENV_ID`` and ``--problem
module:attribute`` write what a named experiment writes; wrong references exit 2 naming
what was passed."""

from __future__ import annotations

import json
import sys
import textwrap

import pytest

from rimeo_ppl.cli import main
from rimeo_ppl.errors import MDPValidationError
from rimeo_ppl.experiments.problems import load_problem, problem_experiment, problem_label

gym = pytest.importorskip("gymnasium")
SMALL = ["--runs", "2", "--sessions", "2", "--trajectories", "2", "--length", "5",
         "--methods", "rimeo,rifom", "--no-progress"]


def _files(folder):
    return sorted(p.name for p in folder.iterdir())


@pytest.fixture(scope="module")
def named_files(tmp_path_factory):
    out = tmp_path_factory.mktemp("named")
    assert main(["experiment", "onion-sim", *SMALL, "--out", str(out)]) == 0
    return _files(out)


def test_gym_environment_writes_what_a_named_experiment_writes(tmp_path, named_files,
                                                               capsys):
    out = tmp_path / "lake"
    rc = main(["experiment", "gym:FrozenLake-v1", "--discount", "0.9", "--make",
               "is_slippery=false", *SMALL, "--out", str(out)])
    assert rc == 0 and "final LBA" in capsys.readouterr().out
    assert _files(out) == named_files
    cfg = json.loads((out / "results.json").read_text())["config"]
    assert cfg["domain"] == "FrozenLake-v1" and cfg["runs"] == 2 and cfg["length"] == 5


def test_module_attribute_problem_and_its_defaults(tmp_path, monkeypatch, named_files):
    (tmp_path / "my_problem_mod.py").write_text(textwrap.dedent("""
        import gymnasium as gym
        from rimeo_ppl.interop import from_gymnasium

        def make():
            return from_gymnasium(gym.make("FrozenLake-v1", is_slippery=False),
                                  discount=0.8, name="my/lake")

        PROBLEM = make()
    """))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(tmp_path))])
    for ref in ("my_problem_mod:make", "my_problem_mod:PROBLEM"):
        prob = load_problem(ref)
        assert prob.name == "my/lake" and prob.mdp().discount == 0.8
    assert main(["experiment", "--problem", "my_problem_mod:make", *SMALL]) == 0
    assert _files(tmp_path / "runs" / "my-lake") == named_files   # runs/<label>
    spec = problem_experiment(prob)
    assert (spec.name, spec.runs, spec.noise) == ("my-lake", 10, 0.1)


def test_a_finite_horizon_caps_the_length():
    pytest.importorskip("seals")
    prob = load_problem("gym:seals/CliffWorld7x4-v0")      # seals: through from_seals
    assert (prob.mdp().horizon, prob.mdp().discount) == (9, 1.0)
    assert problem_label(prob) == "seals-CliffWorld7x4-v0"
    assert problem_experiment(prob).length == 9
    with pytest.raises(MDPValidationError, match="horizon 9"):
        problem_experiment(prob, length=12)


@pytest.mark.parametrize("args,message", [
    (["gym:Nope-v0"], "has no environment 'Nope-v0'"),
    (["gym:CartPole-v1"], "transition table"),
    (["--problem", "no_such_module_xyz:make"], "cannot import module 'no_such_module_xyz'"),
    (["--problem", "json:nothing_here"], "has no attribute 'nothing_here'"),
    (["--problem", "json:dumps"], "dumps needs arguments"),
    (["--problem", "json:decoder"], "expected a TabularProblem"),
    (["--problem", "nocolon"], "module:attribute"),
    (["onion-sim", "--problem", "json:dumps"], "not both"),
    (["onion-sim", "--discount", "0.9"], "gym:ENV_ID only"),
    (["gym:FrozenLake-v1", "--discount", "1.5"], "discount in [0, 1)"),
    (["nope"], "unknown experiment 'nope'"),
    ([], "give NAME"),
])
def test_wrong_problems_exit_2_naming_what_was_passed(args, message, capsys):
    with pytest.raises(SystemExit) as e:
        main(["experiment", *args])
    assert e.value.code == 2
    assert message in capsys.readouterr().err
