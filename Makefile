# The README's commands. `make demo` runs the main job, `make test` the tests; both set up
# .venv on first use (Python >= 3.11), so a fresh clone needs nothing else.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
KERNEL := kernel
DURATION ?= 35   # s: the whole paper scenario (contact from 10 s, release from the wall at 25 s)
SCENARIO ?= paper-law2
OUT ?= out/demo

.PHONY: all kernel demo sim test test-fast test-fuzz check bench soak clean

all: $(KERNEL)  # plain `make`: the venv, the install and the kernel's AOT build

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	$(VENV)/bin/rerun analytics disable >/dev/null 2>&1 || true
	touch $(STAMP)

# The kernel compiled ahead of time beside its source (~1.5-2.5 min; rebuilt when the build's recorded
# hash of kernel.py, numpy and the CPU no longer matches, ~0.3 s to check): no process then imports
# numba or compiles. Where it cannot be built, this warms numba's cache instead.
$(KERNEL): $(STAMP)
	$(PY) -m teleop.shared.model.kernel --aot


demo: $(KERNEL)
	$(VENV)/bin/teleop-demo --scenario $(SCENARIO) --duration $(DURATION) --out $(OUT) --viewer save

sim: $(KERNEL)
	$(VENV)/bin/teleop-sim --scenario $(SCENARIO) --out out/sim

# make test runs in two phases: every test not marked `serial` on TEST_JOBS pytest-xdist workers,
# then the `serial` ones (daemons at 1 kHz, timings, rates) alone. Both phases always run; the
# target fails if either did. TEST_MARKS narrows both (test-fast: no processes of the project).
TEST_JOBS ?= 2
TEST_MARKS ?=
FAST_MARKS := not multiprocess and not soak and not netns and not fuzz
define two_phase_pytest
	@status=0; \
	echo "== parallel phase: pytest -n $(TEST_JOBS) -m \"not serial$(if $(1), and $(1))\""; \
	$(PY) -m pytest -q -n $(TEST_JOBS) -m "not serial$(if $(1), and $(1))" || status=1; \
	echo "== serial phase: pytest -p no:xdist -m \"serial$(if $(1), and $(1))\""; \
	$(PY) -m pytest -q -p no:xdist -m "serial$(if $(1), and $(1))" || status=1; \
	exit $$status
endef

test: $(KERNEL)
	$(call two_phase_pytest,$(TEST_MARKS))

test-fuzz: $(KERNEL)
	$(PY) -m pytest -q -m fuzz

test-fast: $(KERNEL)
	$(call two_phase_pytest,$(FAST_MARKS))

# lint, format and types; mypy reads the package through .venv/mypy/teleop, a link to this folder
# (the root is the package teleop: pyproject.toml's [tool.mypy] says why)
check: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	mkdir -p $(VENV)/mypy && ln -sfn ../.. $(VENV)/mypy/teleop
	$(VENV)/bin/mypy

bench: $(KERNEL)
	$(PY) -m teleop.tools.bench --out docs/BENCHMARKS.md

soak: $(KERNEL)
	$(VENV)/bin/teleop-soak --duration $(DURATION) --profile jitter-loss --out out/soak

clean:
	rm -rf out .pytest_cache .mypy_cache .ruff_cache
