"""The tutorial notebooks in notebooks/: committed clean, and (on request) executed.

The structural checks are fast and always run: every notebook is valid nbformat 4, uses the
``python3`` kernel, is committed with its outputs cleared (nbmake executes it), and every
code cell parses as Python (IPython magics stripped).

Executing the notebooks takes about a minute on two cores, more than this suite's budget,
so it runs only with ``RIMEO_RUN_NOTEBOOKS=1``; the direct way is
``OMP_NUM_THREADS=1 .venv/bin/pytest -q --nbmake notebooks/``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))
EXPECTED = (
    "01_quickstart.ipynb",
    "02_onion_sorting.ipynb",
    "03_swap_priors_and_observation_models.ipynb",
    "04_pybullet_onion_sorting.ipynb",
    "05_your_own_mdp.ipynb",
)
ids = [p.name for p in NOTEBOOKS]


def test_all_notebooks_present():
    assert set(EXPECTED) <= {p.name for p in NOTEBOOKS}


def _python_source(cell_source: str) -> str:
    """A code cell without its IPython magics / shell escapes (``%...``, ``!...``)."""
    return "\n".join("" if line.lstrip().startswith(("%", "!")) else line
                     for line in cell_source.splitlines())


@pytest.mark.parametrize("path", NOTEBOOKS, ids=ids)
def test_notebook_is_clean_and_parses(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    assert nb.metadata["kernelspec"]["name"] == "python3"
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, "a tutorial notebook needs code cells"
    assert any(c.cell_type == "markdown" for c in nb.cells)
    for i, cell in enumerate(code):
        assert cell.get("outputs", []) == [], f"code cell {i} has outputs: clear them"
        assert cell.get("execution_count") is None, f"code cell {i} has an execution count"
        ast.parse(_python_source(cell.source), filename=f"{path.name}[code cell {i}]")
    first = code[0].source
    assert "%matplotlib inline" in first, "the first code cell should select the inline backend"

# Executing the notebooks is `make test`'s job: it runs `pytest --nbmake notebooks`.
