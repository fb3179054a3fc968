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
	$(VENV)/bin/usdsmits convert examples/materials/painted_metal.usda -o out/painted_metal_converted.usda \
		--report out/painted_metal_conversion.json
	$(VENV)/bin/usdsmits bake out/scenes/painted_metal.usda --prim /ShaderBall/Ball -o out/standin --resolution 256 \
		--products material,ao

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
