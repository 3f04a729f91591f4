"""Packaging: the distribution's import names (rimeo_ppl only; domains/ installs as
rimeo_ppl.domains), a user's own ``domains`` package, and pybullet as the optional ``sim``
extra."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

import rimeo_ppl
import rimeo_ppl.domains

ROOT = Path(__file__).resolve().parents[1]


def _run(code_or_args: list[str], cwd: Path, **env: str) -> subprocess.CompletedProcess:
    environ = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    environ.update({"OMP_NUM_THREADS": "1", **env})
    return subprocess.run([sys.executable, *code_or_args], cwd=cwd, env=environ,
                          capture_output=True, text=True, timeout=300)


def test_package_list_covers_every_package_folder():
    tomllib = pytest.importorskip("tomllib")
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(cfg["packages"])
    dirs = cfg["package-dir"]
    on_disk = set()
    for name, folder in dirs.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder).parts
            on_disk.add(".".join((name, *rel)))
    assert on_disk == listed
    assert all(p == "rimeo_ppl" or p.startswith("rimeo_ppl.") for p in listed)


def test_domains_installs_inside_the_package():
    assert Path(rimeo_ppl.domains.__file__).parent == ROOT / "domains"
    import rimeo_ppl.domains.onion_sorting as onion

    assert onion.mdp().num_states == 19


def test_no_top_level_domains_import_name(tmp_path):
    r = _run(["-c", "import domains"], tmp_path)
    assert r.returncode != 0 and "No module named 'domains'" in r.stderr


def test_a_users_own_domains_package_does_not_break_experiments(tmp_path):
    """The issue's check: ``rimeo experiment onion-sim --runs 2`` next to a local
    ``domains/`` package (which has no onion_sorting)."""
    (tmp_path / "domains").mkdir()
    (tmp_path / "domains" / "__init__.py").write_text("MINE = True\n")
    r = _run(["-m", "rimeo_ppl", "experiment", "onion-sim", "--runs", "2",
              "--out", str(tmp_path / "out"), "--no-progress"], tmp_path)
    assert r.returncode == 0, r.stderr
    assert "final LBA" in r.stdout
    assert (tmp_path / "out" / "results.json").exists()


_NO_PYBULLET = """
import sys
sys.modules["pybullet"] = None          # as if pybullet were not installed
sys.modules["pybullet_data"] = None
import rimeo_ppl
from rimeo_ppl.experiments import experiment, run_experiment
from rimeo_ppl.extras import MissingExtraError
res = run_experiment(experiment("onion-sim", runs=1, sessions=2, methods=("rimeo",)),
                     None, progress=False)
assert len(res["methods"]["rimeo"]["lba"][0]) == 2
try:
    import rimeo_ppl.domains.onion_sorting.sim
except MissingExtraError as exc:
    assert 'rimeo_ppl[sim]' in str(exc), exc
else:
    raise AssertionError("no error without pybullet")
try:
    run_experiment(experiment("onion-pybullet", runs=1, sessions=1, methods=("rimeo",)),
                   None, progress=False)
except MissingExtraError as exc:
    assert 'rimeo_ppl[sim]' in str(exc), exc
    print("ok")
"""


def test_without_pybullet_tabular_works_and_pybullet_names_the_extra(tmp_path):
    r = _run(["-c", _NO_PYBULLET], tmp_path, RIMEO_CACHE=str(tmp_path / "cache"))
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().endswith("ok")


def build_wheel(out: Path) -> Path:
    """Build the wheel from a clean copy of the package sources (a stale ``build/`` in the
    checkout cannot leak into it); no network, the venv's setuptools."""
    import shutil

    src = out / "src"
    src.mkdir(parents=True)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    for name in ("rimeo_ppl", "domains"):
        shutil.copytree(ROOT / name, src / name,
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps",
                        "--no-build-isolation", "-w", str(out), str(src)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    (wheel,) = out.glob("rimeo_ppl-*.whl")
    return wheel


def test_wheel_contents_and_metadata(tmp_path):
    import zipfile

    wheel = build_wheel(tmp_path)
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        (meta,) = [n for n in names if n.endswith(".dist-info/METADATA")]
        metadata = z.read(meta).decode()
    tops = {n.split("/")[0] for n in names}
    assert tops == {"rimeo_ppl", meta.split("/")[0]}, tops
    # package data: the blemish classifier is shipped (never refitted on first use)
    assert "rimeo_ppl/domains/onion_sorting/assets/blemish_classifier.json" in names
    # every source module of both trees
    for folder, prefix in (("rimeo_ppl", "rimeo_ppl"), ("domains", "rimeo_ppl/domains")):
        for f in (ROOT / folder).rglob("*.py"):
            assert f"{prefix}/{f.relative_to(ROOT / folder).as_posix()}" in names, f
    lines = metadata.splitlines()
    assert "License-Expression: MIT" in lines
    assert "Requires-Dist: torch<3,>=2.4" in lines  # a range; the pin is constraints.txt
    assert "Classifier: Programming Language :: Python :: 3.11" in lines
    pybullet = [x for x in lines if x.startswith("Requires-Dist: pybullet")]
    assert pybullet and all('extra == "sim"' in x for x in pybullet)
