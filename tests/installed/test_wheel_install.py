"""The built wheel in a fresh venv without pybullet (``make test`` runs this file in
``.venv-peers`` with RIMEO_INSTALLED_WHEEL=1; elsewhere it is skipped).

The issue's "done when": convert FrozenLake 8x8 and a seals tabular environment, run RIMEO
on simulated noisy demonstrations of each, draw the figures with ``rimeo plot``; with a
local ``domains/`` package present, ``rimeo experiment onion-sim --runs 2`` works.
"""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
import sysconfig
import warnings
from pathlib import Path

import pytest

if not os.environ.get("RIMEO_INSTALLED_WHEEL"):
    pytest.skip("runs in the wheel-install venv (make test-installed)", allow_module_level=True)

import rimeo_ppl  # noqa: E402

RIMEO = Path(sys.executable).parent / "rimeo"  # the wheel's console script
warnings.filterwarnings("ignore", category=DeprecationWarning)


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env.pop("PYTHONPATH", None)
    return subprocess.run([str(RIMEO), *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=600)


def test_installed_from_the_wheel_without_pybullet():
    site = Path(sysconfig.get_paths()["purelib"]).resolve()
    assert Path(rimeo_ppl.__file__).resolve().is_relative_to(site), rimeo_ppl.__file__
    with pytest.raises(ImportError):
        import pybullet  # noqa: F401
    from rimeo_ppl.extras import MissingExtraError

    with pytest.raises(MissingExtraError, match=r"rimeo_ppl\[sim\]"):
        importlib.import_module("rimeo_ppl.domains.onion_sorting.sim")
    from importlib.resources import files

    asset = files("rimeo_ppl.domains.onion_sorting") / "assets" / "blemish_classifier.json"
    assert json.loads(asset.read_text())["version"] >= 1  # package data is installed
    r = _run(["--version"], Path.cwd())
    assert r.returncode == 0 and rimeo_ppl.__version__ in r.stdout


def _frozenlake():
    import gymnasium as gym

    from rimeo_ppl.interop import from_gymnasium

    return from_gymnasium(gym.make("FrozenLake-v1", map_name="8x8"), discount=0.95,
                          initial="uniform",
                          noisy_features=[f"state_bit{j}" for j in range(6)])


def _cliff_world():
    import gymnasium as gym
    import seals  # noqa: F401  (registers the ids)

    from rimeo_ppl.interop import from_seals

    return from_seals(gym.make("seals/CliffWorld7x4-v0"))


@pytest.mark.parametrize("make,length", [(_frozenlake, 8), (_cliff_world, 9)],
                         ids=["frozenlake-8x8", "seals-cliffworld"])
def test_convert_learn_and_plot(make, length, tmp_path):
    from rimeo_ppl.experiments import ExperimentSpec, run_experiment

    problem = make()
    spec = ExperimentSpec(name=problem.name.replace("/", "-"), domain=problem,
                          methods=("rimeo",), runs=2, sessions=2, trajectories=3,
                          length=length, noise=0.1)
    out = tmp_path / "results"
    res = run_experiment(spec, out, progress=False, plots=False)
    lba = res["methods"]["rimeo"]["lba"]
    assert len(lba) == 2 and all(0.0 <= v <= 1.0 for run in lba for v in run)
    r = _run(["plot", str(out)], tmp_path)
    assert r.returncode == 0, r.stderr
    assert {"lba.png", "kl.png", "reliability.png"} <= {p.name for p in out.iterdir()}


def test_onion_sim_next_to_a_local_domains_package(tmp_path):
    (tmp_path / "domains").mkdir()
    (tmp_path / "domains" / "__init__.py").write_text("MINE = True\n")
    r = _run(["experiment", "onion-sim", "--runs", "2", "--out", str(tmp_path / "out"),
              "--no-progress"], tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "out" / "results.csv").exists() and "final LBA" in r.stdout
