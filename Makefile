# Two commands on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench results venv clean-venv

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip
	$(PIP) install --quiet -c constraints.txt torch==2.13.0
	$(PIP) install --quiet -c constraints.txt -e ".[test,sim]"
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(PY) -m rimeo_ppl demo

# One pytest run: the unit tests and the notebooks (executed through nbmake).
test: $(STAMP)
	$(PY) -m pytest -q tests --nbmake notebooks

lint: $(STAMP)
	$(VENV)/bin/ruff check .

bench: $(STAMP)
	$(PY) benchmarks/planning.py --quick
	$(PY) benchmarks/posterior.py
	$(PY) benchmarks/sessions.py --sessions 100
	$(PY) benchmarks/methods.py
	$(PY) benchmarks/simulation.py

# Every comparison at the paper's sizes (long: tens of minutes on 2 cores), then
# docs/results.md with our numbers beside the paper's.
EXPERIMENT := $(PY) -m rimeo_ppl experiment
results: $(STAMP)
	$(EXPERIMENT) onion-sim --methods all --jobs 2 --out runs/onion-sim
	$(EXPERIMENT) patrol-sim --methods all --jobs 2 --out runs/patrol-sim
	$(EXPERIMENT) onion-pybullet --methods all --jobs 2 --out runs/onion-pybullet
	$(EXPERIMENT) onion-sorting --methods all --jobs 2 --out runs/onion-sorting
	$(EXPERIMENT) patrol-pybullet --methods all --jobs 2 --out runs/patrol-pybullet
	$(PY) -m rimeo_ppl report --runs-dir runs --out docs/results.md

clean-venv:
	rm -rf $(VENV)
