# make run   - create .venv, install, run the main job on an embedded local Ray
# make test  - create .venv, install, run the test suite (two pytest-xdist workers)
# make test-fast - the suite without the tests marked slow (pytest -m "not slow")
# make lint  - ruff check and ruff format --check over the code, the tests and the benches
# make docker-engine - a Docker engine and compose tool (Debian's packages), dockerd started
# make docker-image  - that, the stand-in base image and glucorl's image (docker/dev-engine.sh)
# make test-docker   - build the image, run head + 2 workers + a smoke job with compose
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
RUN_ARGS ?=

.PHONY: venv run test test-fast lint bench clean docker-engine docker-image test-docker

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
	$(PY) -m pytest -q -n 2 --durations=15

test-fast: venv
	$(PY) -m pytest -q -n 2 -m "not slow" --durations=15

lint: venv
	$(VENV)/bin/ruff check glucorl workers tests bench launch.py
	$(VENV)/bin/ruff format --check glucorl workers tests bench launch.py

docker-engine:
	docker/dev-engine.sh engine

docker-image:
	docker/dev-engine.sh all

test-docker: venv
	GLUCORL_DOCKER_TEST=1 $(PY) -m pytest -q -s tests/test_docker.py

bench: venv
	$(PY) bench/sim_throughput.py

clean:
	rm -rf $(VENV) build *.egg-info
