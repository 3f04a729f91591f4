"""The API reference builds with warnings as errors (``make docs``), and every public name
of the documented packages has its entry (docs/api/conf.py generates the pages from each
package's ``__all__``)."""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import re
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("sphinx")
pytest.importorskip("myst_parser")
ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("rimeo_docs_conf", ROOT / "docs" / "api" / "conf.py")
conf = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(conf)


@pytest.fixture(scope="module")
def html(tmp_path_factory):
    out = tmp_path_factory.mktemp("html")
    res = subprocess.run([sys.executable, "-m", "sphinx", "-b", "html", "-W", "--keep-going",
                          "-q", "-E", "-d", str(out / ".doctrees"), str(ROOT / "docs" / "api"),
                          str(out)], capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 0, res.stdout + res.stderr   # -W: any warning fails
    return out


def test_every_public_name_has_an_entry(html):
    pages = {p.stem: p.read_text() for p in (html / "reference").glob("*.html")}
    ids = {i for text in pages.values() for i in re.findall(r'id="([\w.]+)"', text)}
    for pkg in conf.PACKAGES:
        assert pkg in pages, pkg
        for name in importlib.import_module(pkg).__all__:
            obj = getattr(importlib.import_module(pkg), name)
            if inspect.ismodule(obj):
                assert obj.__name__ in pages, obj.__name__
                continue
            # described here, or on the page of the package it comes from (linked)
            targets = re.findall(rf'href="[\w.]*\.html#([\w.]+\.{re.escape(name)})"',
                                 pages[pkg])
            assert f"{pkg}.{name}" in ids or any(t in ids for t in targets), (pkg, name)


def test_the_guide_and_the_session_api_are_in(html):
    assert "Bring your own problem" in (html / "readme.html").read_text()
    assert (html / "design.html").exists() and (html / "errors.html").exists()
    learners = (html / "reference" / "rimeo_ppl.learners.html").read_text()
    for member in ("RIMEO.session", "RIMEO.policy", "RIMEO.planning_policy", "RIMEO.save"):
        assert f'id="rimeo_ppl.learners.{member}"' in learners, member
