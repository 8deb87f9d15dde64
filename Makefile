# Two set-up commands on a fresh machine (see README):
#   make demo   creates .venv, installs ecopilot, runs the distributed demo
#   make test   creates .venv, installs ecopilot with test extras, runs the test suite
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

# uv (Astral's installer, from PyPI) resolves and installs the same packages as pip in seconds
# instead of a minute; pip alone is the fallback where no uv wheel exists
$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet uv && $(BIN)/uv pip install --quiet --python $(BIN)/python -e ".[test]" \
	  || { $(BIN)/pip install --quiet --upgrade pip && $(BIN)/pip install --quiet -e ".[test]"; }
	touch $(STAMP)

.PHONY: install demo simulate test test-lab bench
install: $(STAMP)

demo: $(STAMP)
	$(BIN)/ecopilot demo --out out/demo

simulate: $(STAMP)
	$(BIN)/ecopilot simulate --track circuit --speed 18 --assist none --json out/simulate.json

# two phases: what asserts no wall-clock deadline on two workers (pytest-xdist, a file per worker),
# then the `realtime` tests alone (a deadline measured beside another test would measure the
# neighbour); both always run, the exit status is the first failure's
test: $(STAMP)
	@rc=0; \
	$(BIN)/python -m pytest -q -m "not lab and not realtime" -n 2 --dist loadfile --durations=10 || rc=$$?; \
	$(BIN)/python -m pytest -q -m "realtime and not lab" --durations=15 || { r=$$?; [ $$rc -ne 0 ] || rc=$$r; }; \
	exit $$rc

# the long real-time lab runs (the example plan's four conditions in real time, a distributed
# virtual study, the 1 kHz trial, the study's one-reader test on a 1 kHz trial): 15-20 minutes, kept out of
# `make test` for its 15-minute CI budget
test-lab: $(STAMP)
	$(BIN)/python -m pytest -q -m lab --durations=10

# the bench extra: SIPPY (sippy-unipi), the identification baseline of `ecopilot bench`
bench: $(STAMP)
	$(BIN)/uv pip install --quiet --python $(BIN)/python -e ".[test,bench]" || $(BIN)/pip install --quiet -e ".[test,bench]"
	$(BIN)/ecopilot bench --json out/bench.json
