# vt-liquid: `make demo` runs the pipeline on the simulated rig; `make test` runs the suite.
# Both create the virtual environment they need.

PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# A local wheel folder (the CPU build of torch) is used when the machine has one.
FIND_LINKS := $(if $(wildcard /opt/wheels),--find-links /opt/wheels,)
PACKAGES := schemas rigs recorder labeling training replay

.PHONY: venv test test-fast demo lint bench schemas clean-demo results

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install -q $(FIND_LINKS) -e '.[dev]'
	touch $(STAMP)

venv: $(STAMP)

test: $(STAMP)
	$(VENV)/bin/pytest -q

# The edit loop's subset: everything but the tests marked slow (end to end, many iterations).
test-fast: $(STAMP)
	$(VENV)/bin/pytest -q -m "not slow"

demo: $(STAMP)
	$(PY) -m replay.demo $(DEMO_ARGS)

clean-demo: $(STAMP)
	$(PY) -m replay.demo --fresh $(DEMO_ARGS)

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy $(PACKAGES)

bench: $(STAMP)
	@set -e; for b in bench/bench_*.py; do echo "== $$b"; $(PY) $$b; done

# Regenerate docs/results.md on the simulated rig (hours on 2 cores; resumable; see docs/results.md).
results: $(STAMP)
	$(PY) bench/results.py $(RESULTS_ARGS)

# Regenerate schemas/vt_liquid_pb2.py(i) from schemas/proto/ (grpcio-tools is pinned in [dev]).
schemas: $(STAMP)
	$(PY) -m grpc_tools.protoc -I schemas/proto --python_out=schemas --pyi_out=schemas schemas/proto/vt_liquid.proto
