# make run   - create .venv, install, run the main job on an embedded local Ray
# make test  - create .venv, install, run the test suite
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
RUN_ARGS ?=

.PHONY: venv run test bench clean

venv: $(VENV)/.installed

# torch==2.13.0 first: this machine has its CPU wheel locally; any other request for torch
# would download a multi-GB CUDA build.
$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q torch==2.13.0
	$(PIP) install -q -e '.[test]'
	touch $@

run: venv
	$(PY) launch.py run $(RUN_ARGS)

test: venv
	$(PY) -m pytest -q --durations=10

bench: venv
	$(PY) bench/sim_throughput.py

clean:
	rm -rf $(VENV) build *.egg-info
