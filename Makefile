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

HERO := examples/hero/painted_metal_ball.usda

# the contact sheets, then the hero: bake its standin, convert it, render full vs standin (out/demo_summary.json)
demo: $(STAMP)
	$(VENV)/bin/usdsmits demo -o out
	$(VENV)/bin/usdsmits bake $(HERO) --prim /ShaderBall/Ball -o out/standin --resolution 512 --products material \
		--quiet --json > out/standin_bake.json
	$(VENV)/bin/usdsmits convert $(HERO) -o out/hero_converted.usda --report out/hero_conversion.json
	$(PY) examples/hero/side_by_side.py $(HERO) out/standin -o out/standin_side_by_side.png \
		--summary out/demo_summary.json --step demo=out/summary.json --step bake=out/standin_bake.json \
		--step convert=out/hero_conversion.json

test: $(STAMP)
	$(PY) -m pytest -q tests

bench: $(STAMP)
	$(PY) bench/evaluator.py
	$(PY) bench/layering_cost.py
	$(PY) bench/layering_accuracy.py
	$(PY) bench/conversion_throughput.py
	$(PY) bench/conversion_fidelity.py
	$(PY) bench/preview_authoring.py
	$(PY) bench/tracer.py
	$(PY) bench/bake_raster.py

tables: $(STAMP)
	$(PY) -m usdsmits.model.tables.precompute
	$(PY) -m usdsmits.model.tables.precompute_aniso
	$(PY) converters/precompute_fits.py
	find usdsmits -name "*.nbi" -delete -o -name "*.nbc" -delete

clean:
	rm -rf $(VENV) out build *.egg-info
