# demcal: `make demo` runs the default study, `make test` the test suite. Both set up what they need.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
DEMCAL := $(VENV)/bin/demcal
STAMP  := $(VENV)/.demcal-installed
PYTEST_ARGS ?=

.PHONY: demo test test-all test-engine test-slurm lint engine meshes bending paper-doe bench clean-runs

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $@

engine:
	@scripts/ensure-liggghts.sh

demo: $(STAMP) engine
	$(DEMCAL) run studies/demo.toml
	$(DEMCAL) compare studies/demo.toml
	$(DEMCAL) report studies/demo.toml

test: $(STAMP) engine
	$(PY) -m pytest -m "not slow and not slurm" $(PYTEST_ARGS)

test-all: $(STAMP) engine
	$(PY) -m pytest $(PYTEST_ARGS)

test-engine: $(STAMP) engine
	$(PY) -m pytest -m "engine and not slurm" $(PYTEST_ARGS)

# The Slurm backend on a throw-away single-node cluster (root; installs Slurm if missing). The cluster
# is stopped, and its folder removed, however the tests end.
test-slurm: $(STAMP) engine
	@dir=$$(mktemp -d /tmp/demcal-slurm.XXXXXX) && chmod 755 "$$dir" || exit 1; \
	cleanup() { scripts/slurm-cluster.sh stop "$$dir"; rm -rf "$$dir"; }; \
	trap cleanup EXIT; trap 'exit 130' INT TERM; \
	if scripts/slurm-cluster.sh start "$$dir" >/dev/null; then export SLURM_CONF="$$dir/slurm.conf"; fi; \
	$(PY) -m pytest -m slurm $(PYTEST_ARGS)

lint: $(STAMP)
	$(VENV)/bin/ruff check src tests benchmarks

meshes: $(STAMP)
	$(DEMCAL) meshes studies/*.toml studies/bending/bending.toml

bending: $(STAMP) engine
	$(DEMCAL) bending-stage studies/bending/stage.toml

paper-doe: $(STAMP)
	$(PY) -m demcal.doe.paper --out runs/paper-doe

bench: $(STAMP) engine
	for b in benchmarks/*.py; do $(PY) $$b || exit 1; done

clean-runs:
	find runs -mindepth 1 -maxdepth 1 ! -name README.md ! -name .gitignore -exec rm -rf {} +
