# Two commands do everything on a fresh machine with Python 3.11:
#   make demo   creates .venv if missing, installs ndsweep, runs a real job, writes results/
#   make test   creates .venv if missing, installs ndsweep with its test extras, runs the suite
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test lint clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/ndsweep torque --cart studies/paper_cart.toml --step-height 0.016
	$(VENV)/bin/ndsweep simulate --cart studies/paper_cart.toml --step-height 0.016 \
		--torque 3.93 --t-offset 3.0 --out results/demo_run.parquet --plot results/demo_run.png

test: $(STAMP)
	$(PY) -m pytest -q

lint: $(STAMP)
	$(VENV)/bin/ruff check ndsweep tests benchmarks studies

clean:
	rm -rf $(VENV) .pytest_cache
