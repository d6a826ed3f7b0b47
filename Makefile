# One-command entry points: `make train` (set up, then the demo run) and `make test` (set up, then the suite).
VENV ?= .venv
PYTHON ?= python3
# This machine class has a CPU build of torch 2.13.0 on disk; on a CUDA machine PyPI's Linux wheel of the
# same version is a CUDA build. Override to pick another build, e.g. `make setup TORCH="torch==2.13.0"`.
TORCH ?= torch==2.13.0
BIN := $(VENV)/bin

.PHONY: setup train test test-fast lint prometheus clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet "$(TORCH)" -e ".[all,dev]"
	touch $@

# ARGS: more `avtd-dist train` arguments, e.g. `make train ARGS="--env Hopper-v5 --steps 20000"`.
train: setup
	$(BIN)/avtd-dist train $(ARGS)

# The Prometheus server the observability tests scrape with (Debian's package; needs root or sudo).
prometheus:
	@command -v prometheus >/dev/null 2>&1 || { \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq --no-install-recommends prometheus >/dev/null; }

# The whole suite, slow tests included (learning curves, Ray cluster, faults, a real Prometheus).
test: setup prometheus
	$(BIN)/pytest tests -m "slow or not slow" -p no:cacheprovider --durations=40

# The fast suite, what a bare `pytest` runs (pyproject addopts).
test-fast: setup
	$(BIN)/pytest tests -m "not slow" -p no:cacheprovider

lint: setup
	$(BIN)/ruff check avtd_dist tests tools examples
	$(BIN)/mypy avtd_dist

clean:
	rm -rf $(VENV) runs .pytest_cache
