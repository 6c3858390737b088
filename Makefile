# The commands of README.md (setup, train, reproduce, test, test-fast, lint) and of docs/deployment.md
# (deploy-test, deploy-up, deploy-clean), and clean.  Each that runs Python creates .venv first and
# installs what it needs; torch==2.13.0 comes from whatever index pip is configured to use.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup train reproduce test test-fast lint clean deploy-test deploy-up deploy-clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[test,sb3]'
	touch $(STAMP)

setup: $(STAMP)

train: $(STAMP)
	$(BIN)/rpf-train $(ARGS)

# the paper's grid (RPF and DQN x seeds 0-3; 5M transitions each), resumable; then results/ (docs/training.md)
reproduce: $(STAMP)
	$(BIN)/rpf-reproduce $(ARGS)

# the whole suite; first the Debian tools its tests use, where root and apt allow (else they skip, named)
# Two workers, a test file each at a time (--dist loadfile): most slow tests wait on processes they
# started rather than compute, so two share the 2 cores well (docs/testing.md); PYTEST_ARGS=-n0: serial.
test: $(STAMP)
	tests/install_tools.sh
	$(BIN)/python -m pytest -n 2 --dist loadfile $(PYTEST_ARGS)

# the edit-test loop: everything but the tests marked slow (multi-process runs, chaos, netns, outage,
# end-to-end, the shipped results)
test-fast: $(STAMP)
	$(BIN)/python -m pytest -m "not slow" -n 2 --dist loadfile $(PYTEST_ARGS)

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) build *.egg-info

# The compose stack (deploy/docker-compose.yml) under podman for a few minutes, with its figures
# (docs/deployment.md): root; installs podman, runc, docker-compose, debootstrap when missing and
# builds the images when needed.  deploy-up runs the stack until Ctrl-C; deploy-clean removes the images.
deploy-test: $(STAMP)
	deploy/install_tools.sh
	$(BIN)/python -m rpf.deploy.deploy_check $(ARGS)

deploy-up: $(STAMP)
	deploy/install_tools.sh
	deploy/build_image.sh
	$(BIN)/python -m rpf.deploy.podman_stack up $(ARGS)

deploy-clean:
	deploy/build_image.sh --remove
