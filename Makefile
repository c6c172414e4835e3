# Two commands on a fresh machine: `make run` serves the bundled model, `make test` runs the tests.
# Both build on `make venv`, which creates or updates .venv (the CLI is then .venv/bin/uniad).
PY ?= python3
VENV := .venv
STAMP := $(VENV)/.installed

.PHONY: venv run test lint format clean

venv: $(STAMP)

$(STAMP): pyproject.toml requirements.lock
	test -x $(VENV)/bin/python || $(PY) -m venv $(VENV)
	$(VENV)/bin/pip install -q --upgrade pip
	# onnxruntime-openvino (x86-64 Linux) and onnxruntime install the same module: drop a plain
	# onnxruntime left by an older venv first (elsewhere pip puts it back from pyproject.toml)
	$(VENV)/bin/pip uninstall -y -q onnxruntime 2>/dev/null || true
	$(VENV)/bin/pip install -q -c requirements.lock -e ".[train,dev]"
	touch $(STAMP)

run: venv
	$(VENV)/bin/uniad serve

test: venv
	$(VENV)/bin/python -m pytest -q -ra --durations=25 -n 2 --dist loadfile --no-loadscope-reorder

lint: venv
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: venv
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
