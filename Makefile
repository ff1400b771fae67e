# One install path for people and CI: a local .venv with the CPU PyTorch build first.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.ami3-installed
# The CPU build of torch; override e.g. TORCH_SPEC="torch" for a CUDA machine.
TORCH_SPEC ?= torch==2.13.0
PYTEST_ARGS ?=

.PHONY: install demo test check check-touched bench clean reference configs

install: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q "$(TORCH_SPEC)"
	$(PY) -m pip install -q -e ".[test,dask]"
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/ami3 demo --output-dir demo-output

test: $(STAMP)
	$(PY) -m pytest -q $(PYTEST_ARGS)

# The quick tier: every test not marked slow (about a minute on 2 cores).
check: $(STAMP)
	$(PY) -m pytest -q -m "not slow" $(PYTEST_ARGS)

# The quick tier, failing unless it runs a function of every ami3 module.
check-touched: $(STAMP)
	AMI3_TOUCHED=1 $(PY) -m pytest -q -m "not slow" $(PYTEST_ARGS)

bench: $(STAMP)
	for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

# Regenerate the shipped default configuration from the step parameter specs.
configs: $(STAMP)
	$(PY) -c "from ami3.pipeline import render_default_config as r; open('ami3/configs/ami3.toml', 'w').write(r())"
	$(PY) -c "from ami3.pipeline import render_kernel_config as r; open('ami3/configs/kernel.toml', 'w').write(r())"

# Regenerate the reference products of tests/reference/ (explain why in CHANGELOG.md).
reference: $(STAMP)
	$(PY) -m ami3.batch.make_reference --out tests/reference

clean:
	rm -rf $(VENV) demo-output .pytest_cache
