# demcal: `make demo` runs the default study, `make test` the test suite. Both set up what they need.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
DEMCAL := $(VENV)/bin/demcal
STAMP  := $(VENV)/.demcal-installed
# The slowest tests named at the end of each run, so that a suite grown slower shows where.
PYTEST_ARGS ?= --durations=15
# what `make test` and `make test-latest` run: the fast and the engine tests, not the slow ones
TEST_SELECTION := -m "not slow and not slurm"
# The lock: every package of the venv that `make test` was verified with, pinned with ==.
# pyproject.toml keeps the ranges (for `pip install demcal`); `make lock` refreshes this file.
LOCK   := constraints.txt
# A second venv with the newest versions that pyproject.toml allows, no lock.
LATEST ?= .venv-latest
LATEST_PY := $(LATEST)/bin/python

.PHONY: demo test test-all test-engine test-latest test-slurm latest-venv lock lint engine meshes bending \
	repose-stalk repose-mixture calibrate report paper-doe bench clean-runs scenarios scenarios-check

# The venv is rebuilt from nothing whenever pyproject.toml or the lock changes, and gets exactly the
# locked versions (the build backend too); a package the lock does not pin stops the build.
$(STAMP): pyproject.toml $(LOCK)
	$(PYTHON) -m venv --clear $(VENV)
	$(PY) -m pip install -q -c $(LOCK) --upgrade pip setuptools
	$(PY) -m pip install -q -c $(LOCK) --build-constraint $(LOCK) -e '.[dev]'
	@$(PY) -m pip freeze --all --exclude-editable | LC_ALL=C sort > $(VENV)/installed.txt
	@grep -v '^#' $(LOCK) | LC_ALL=C sort | LC_ALL=C comm -13 - $(VENV)/installed.txt > $(VENV)/unlocked.txt
	@if [ -s $(VENV)/unlocked.txt ]; then \
	  echo "$(VENV) got versions that $(LOCK) does not pin (a new dependency? run make lock):" >&2; \
	  cat $(VENV)/unlocked.txt >&2; exit 1; fi
	touch $@

# Always brought up to the newest allowed versions (needs the package index).
latest-venv:
	test -x $(LATEST_PY) || $(PYTHON) -m venv $(LATEST)
	$(LATEST_PY) -m pip install -q --upgrade pip setuptools
	$(LATEST_PY) -m pip install -q --upgrade --upgrade-strategy eager -e '.[dev]'
	@$(LATEST_PY) -m pip freeze --all --exclude-editable | LC_ALL=C sort > $(LATEST)/installed.txt
	@if [ -f $(LOCK) ]; then echo "$(LATEST): versions that differ from $(LOCK):"; \
	  grep -v '^#' $(LOCK) | LC_ALL=C sort | LC_ALL=C comm -13 - $(LATEST)/installed.txt | sed 's/^/  /' \
	  | grep . || echo "  (none)"; fi

# The test suite against the newest versions that pyproject.toml allows.
test-latest: latest-venv engine
	$(LATEST_PY) -m pytest $(TEST_SELECTION) $(PYTEST_ARGS)

# Refresh the lock: a fresh $(LATEST) with the newest versions; only if `make test-latest` passes there
# is its freeze written to $(LOCK).
lock:
	$(PYTHON) -m venv --clear $(LATEST)
	$(MAKE) --no-print-directory test-latest PYTEST_ARGS=
	{ echo "# Lock file: the versions 'make test' was verified with. The Makefile builds $(VENV) with"; \
	  echo "# 'pip install -c $(LOCK)'. Written by 'make lock' on $$(date -u +%Y-%m-%d) with Python" \
	    "$$($(LATEST_PY) -c 'import platform; print(platform.python_version())'):"; \
	  echo "# a fresh $(LATEST) got the newest versions that pyproject.toml allows, 'make test-latest'"; \
	  echo "# passed there, and this is its 'pip freeze --all' without demcal itself."; \
	  echo "# Do not edit by hand: run 'make lock'."; \
	  $(LATEST_PY) -m pip freeze --all --exclude-editable; } > $(LOCK).new
	mv $(LOCK).new $(LOCK)
	@echo "wrote $(LOCK); the next make test rebuilds $(VENV) with it"

engine:
	@scripts/ensure-liggghts.sh

# The diagnosis loop of the demo: a shipped measurement set with a hidden effect, diagnosed on the
# recorded simulation designs (no engine); the candidate the diagnosis ranks first is added, winner or
# not, and confirmed by live engine runs at its calibrated parameters: the ladder then shows whether
# the error fell (docs/scenarios.md).
LOOP_STUDY := studies/scenarios/heap-size.toml
LOOP_MEAS  := studies/scenarios/recorded/cohesion-strong-measurements.csv
LOOP_SIMS  := studies/scenarios/recorded/heap-size-simulations.csv

demo: $(STAMP) engine
	$(DEMCAL) run studies/demo.toml
	$(DEMCAL) compare studies/demo.toml
	$(DEMCAL) report studies/demo.toml
	$(DEMCAL) diagnose studies/demo.toml
	rm -f runs/heap-size/diagnosis/model.json runs/heap-size/ladder.csv
	$(DEMCAL) diagnose $(LOOP_STUDY) --measurements $(LOOP_MEAS) --simulations $(LOOP_SIMS)
	$(DEMCAL) add-effect $(LOOP_STUDY) top --measurements $(LOOP_MEAS) --simulations $(LOOP_SIMS)
	$(DEMCAL) report $(LOOP_STUDY) --measurements $(LOOP_MEAS)

test: $(STAMP) engine
	$(PY) -m pytest $(TEST_SELECTION) $(PYTEST_ARGS)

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

# The bond stiffness on the demo's stalk of 1 mm particles (docs/calibration.md): 19 runs, some 4 min on
# 2 cores. The paper's 0.5 mm stalk: `demcal stage studies/bending/stage.toml` (some 15 min).
bending: $(STAMP) engine
	$(DEMCAL) stage studies/calibrate-demo/bending-stage.toml

# The stalk-stalk repose stage on the small demo heap (docs/calibration.md): screening, steepest path,
# Box-Behnken, optimum and validation; writes runs/calibrate-demo/repose-stalk/ (calibration.csv).
repose-stalk: $(STAMP) engine
	$(DEMCAL) stage studies/calibrate-demo/repose-stalk.toml

# The stalk-seed stage on the small demo mixture heap, with the stalk stage's contacts fixed (its
# calibration.csv): Box-Behnken, optimum to 44.63 deg and validation; writes runs/calibrate-demo-mixture/.
repose-mixture: $(STAMP) engine
	$(DEMCAL) stage studies/calibrate-demo/repose-mixture.toml

# The calibration in the paper's order, one stage after the other: the bond stiffness (bending), the
# stalk-stalk contacts (repose-stalk), the stalk-seed contacts (repose-mixture); then the page over all.
STAGES := studies/calibrate-demo/bending-stage.toml studies/calibrate-demo/repose-stalk.toml \
	studies/calibrate-demo/repose-mixture.toml
calibrate: $(STAMP) engine
	$(MAKE) --no-print-directory bending
	$(MAKE) --no-print-directory repose-stalk
	$(MAKE) --no-print-directory repose-mixture
	$(MAKE) --no-print-directory report

# One page over the stages that have run (runs/calibration/report.html); names the ones that have not.
report: $(STAMP)
	$(DEMCAL) calibration-report $(STAGES)

paper-doe: $(STAMP)
	$(DEMCAL) doe paper --out runs/paper-doe

# Hidden-effect scenarios (docs/scenarios.md). Recording runs the engine for a long time, once; it resumes
# where it stopped and writes small CSV tables into studies/scenarios/recorded/ (committed).
scenarios: $(STAMP) engine
	$(DEMCAL) scenarios record studies/scenarios/scenarios.toml
	$(DEMCAL) scenarios record studies/scenarios/general.toml

# The diagnosis on the recorded scenarios over 20 noise realisations each, against the pass criteria
# (general.toml: other magnitudes and effects, counts reported only). It exits non-zero while a
# scenario falls short of a criterion (docs/scenarios.md, "Measured").
scenarios-check: $(STAMP)
	$(DEMCAL) scenarios check studies/scenarios/general.toml --realisations 20
	$(DEMCAL) scenarios check studies/scenarios/scenarios.toml --realisations 20

bench: $(STAMP) engine
	for b in benchmarks/*.py; do $(PY) $$b || exit 1; done

clean-runs:
	find runs -mindepth 1 -maxdepth 1 ! -name README.md ! -name .gitignore -exec rm -rf {} +
