# Two commands do everything on a fresh machine with Python 3.11:
#   make demo   creates .venv if missing, installs ndsweep, runs a real job, writes results/
#   make test   creates .venv if missing, installs ndsweep with its test extras, runs the suite
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test bench bench-discover studies lint clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/ndsweep run studies/fig7.toml --out results/fig7.parquet --plot results/fig7.png
	$(VENV)/bin/ndsweep torque --cart studies/paper_cart.toml --step-height 0.016
	$(VENV)/bin/ndsweep simulate --cart studies/paper_cart.toml --step-height 0.016 \
		--torque 3.93 --t-offset 3.0 --out results/demo_run.parquet --plot results/demo_run.png

# Every shipped study, results and pictures under results/.
studies: $(STAMP)
	for s in fig2 fig7 table2 design_map climb_map friction_map fig7_friction approach; do \
		$(VENV)/bin/ndsweep run studies/$$s.toml --out results/$$s.parquet \
			--plot results/$$s.png --no-progress || exit 1; done
	$(VENV)/bin/ndsweep discover studies/data/table2.csv --cart studies/paper_cart.toml \
		--out results/discover_table2
	$(VENV)/bin/ndsweep discover studies/data/table2.csv --cart studies/paper_cart.toml \
		--set wheel_inertia=8e-4 --out results/discover_table2_slip
	$(VENV)/bin/ndsweep plan studies/data/table2.csv --cart studies/paper_cart.toml \
		--set wheel_inertia=8e-4 --out results/plan_table2

# Speed and memory against a numba-compiled peer and a scipy baseline in the same run,
# then one process against a 2-worker Dask LocalCluster; writes results/benchmarks.json.
BENCH_STAMP := $(VENV)/.installed-bench
$(BENCH_STAMP): $(STAMP)
	$(PY) -m pip install --quiet -e '.[test,bench]'
	touch $(BENCH_STAMP)

bench: $(BENCH_STAMP)
	$(PY) -m benchmarks.bench_sweep
	$(PY) -m benchmarks.bench_scale

# Confusion matrix of `ndsweep discover` on synthetic campaigns, the lab's loop closed with
# `plan`, and warm speed cases; writes results/discover_confusion.json (about 18 minutes).
bench-discover: $(STAMP)
	$(PY) -m benchmarks.bench_discover

# The suite on pytest-xdist, one worker per core, each test file on one worker (its
# module fixtures and compiled programs stay together); PYTEST_ARGS= runs one process.
PYTEST_ARGS ?= -n auto --dist loadfile
test: $(STAMP)
	$(PY) -m pytest -q $(PYTEST_ARGS)

# Lint and type-check (CI runs this before the tests).
lint: $(STAMP)
	$(VENV)/bin/ruff check ndsweep tests benchmarks studies
	$(VENV)/bin/ruff format --check ndsweep tests benchmarks studies
	$(VENV)/bin/mypy

clean:
	rm -rf $(VENV) .pytest_cache
