# Two commands on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
STAMP := $(VENV)/.installed
# A second venv: the built wheel without pybullet, with imitation (its pins: gymnasium
# 0.29 and about 65 packages) and seals. `make test` creates it and tests the wheel there.
PEERS := .venv-peers
PEERS_PY := $(PEERS)/bin/python
PEERS_STAMP := $(PEERS)/.installed
WHEEL_DIR := build/wheel

.PHONY: demo test test-suite test-installed wheel lint bench results venv clean-venv docs

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip "setuptools>=77" wheel
	$(PIP) install --quiet -c constraints.txt torch==2.13.0
	$(PIP) install --quiet -c constraints.txt -e ".[test,sim,ray,docs]"
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(PY) -m rimeo_ppl demo

# The unit tests and the notebooks (executed through nbmake) in .venv, then the wheel in
# a fresh venv of its own.
test: test-suite test-installed

# One thread per test process: the machine has 2 cores (shared); see docs/CONVENTIONS.md.
test-suite: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) -m pytest -q tests --nbmake notebooks

wheel: $(STAMP)
	bash .ci/build_wheel.sh $(PY) $(WHEEL_DIR)

$(PEERS_STAMP): pyproject.toml constraints.txt
	rm -rf $(PEERS)
	$(PYTHON) -m venv $(PEERS)
	$(PEERS_PY) -m pip install --quiet --upgrade pip
	$(PEERS_PY) -m pip install --quiet -c constraints.txt torch==2.13.0 "imitation==1.0.1" \
		"seals>=0.2.1" "pytest>=7"
	touch $(PEERS_STAMP)

# `pip install <wheel>` (its dependencies; never pybullet), then the wheel's own files
# again (same version number, new code); `-P`: the checkout is not on sys.path, so the
# tests import the installed package.
test-installed: wheel $(PEERS_STAMP)
	$(PEERS_PY) -m pip install --quiet -c constraints.txt $(WHEEL_DIR)/rimeo_ppl-*.whl
	$(PEERS_PY) -m pip install --quiet --force-reinstall --no-deps $(WHEEL_DIR)/rimeo_ppl-*.whl
	OMP_NUM_THREADS=1 RIMEO_INSTALLED_WHEEL=1 $(PEERS_PY) -P -m pytest -q -p no:cacheprovider \
		tests/installed tests/test_interop.py tests/test_interop_problem.py \
		tests/test_docs.py

# The API reference (docs/api: Sphinx, autodoc + napoleon; warnings are errors) in
# build/docs/html; tests/test_api_docs.py builds it too.
docs: $(STAMP)
	$(PY) -m sphinx -b html -W --keep-going -q docs/api build/docs/html
	@echo "wrote build/docs/html/index.html"

lint: $(STAMP)
	$(VENV)/bin/ruff check .

bench: $(STAMP)
	$(PY) benchmarks/planning.py --quick
	$(PY) benchmarks/posterior.py
	$(PY) benchmarks/sessions.py --sessions 100
	$(PY) benchmarks/methods.py
	$(PY) benchmarks/simulation.py
	$(PY) benchmarks/executors.py
	$(PY) benchmarks/first_call.py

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
	rm -rf $(VENV) $(PEERS)
