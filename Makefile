# usdsmits — make demo / make test / make bench; each creates .venv on a fresh machine.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test bench tables clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/usdsmits demo -o out

test: $(STAMP)
	$(PY) -m pytest -q tests

bench: $(STAMP)
	$(PY) bench/evaluator.py
	$(PY) bench/layering_cost.py
	$(PY) bench/layering_accuracy.py

tables: $(STAMP)
	$(PY) -m usdsmits.model.tables.precompute
	$(PY) -m usdsmits.model.tables.precompute_aniso
	find usdsmits -name "*.nbi" -delete -o -name "*.nbc" -delete

clean:
	rm -rf $(VENV) out build *.egg-info
