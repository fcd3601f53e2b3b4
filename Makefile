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

# Every package comes from uv.lock (docs/DEPENDENCIES.md says why uv): uv itself is installed by pip,
# at the version and hashes in requirements-uv.txt, into .uv/ beside the venv (never into it: `uv sync`
# keeps the venv exactly as locked). uv never downloads an interpreter here: it uses $(PYTHON).
UV_HOME := .uv
UV      := $(UV_HOME)/bin/uv
export UV_PROJECT_ENVIRONMENT := $(VENV)
export UV_PYTHON_DOWNLOADS := never
LOCK_STALE := uv.lock does not match pyproject.toml: run 'make lock' and commit uv.lock
# one line either way: the lock is stale, or uv could not tell (no network, no Python, ...: its own last line)
LOCK_CHECK = out=$$($(UV) lock --check 2>&1) || { if echo "$$out" | grep -q 'needs to be updated'; \
	then echo "error: $(LOCK_STALE)" >&2; else echo "error: cannot check uv.lock: $$(echo "$$out" | \
	grep -v '^$$' | grep -v '^hint' | tail -1 | sed 's/^error: //')" >&2; fi; exit 1; }

.PHONY: all kernel demo sim test test-fast test-fuzz test-long check check-lock check-latest lock bench soak clean

all: $(KERNEL)  # plain `make`: the venv, the install and the kernel's AOT build

$(UV): requirements-uv.txt
	$(PYTHON) -m pip install --quiet --disable-pip-version-check --root-user-action=ignore --no-deps --require-hashes \
		--upgrade --target $(UV_HOME) -r requirements-uv.txt
	touch $(UV)

# The venv exactly as locked (`uv sync --locked` removes what the lock does not name), the project
# editable in it with its test extra.
$(STAMP): pyproject.toml uv.lock $(UV)
	@$(LOCK_CHECK)
	$(UV) sync --locked --quiet --extra test --python $(PYTHON)
	$(VENV)/bin/rerun analytics disable >/dev/null 2>&1 || true
	touch $(STAMP)

# uv.lock refreshed to the newest versions within pyproject's ranges (commit it with what it changed)
lock: $(UV)
	$(UV) lock --upgrade

# The kernel compiled ahead of time beside its source (~40 s on the 2-core VM; rebuilt when the build's recorded
# hash of the kernel modules, numpy and the CPU no longer matches, ~0.3 s to check): no process then imports
# numba or compiles. Where it cannot be built, this warms numba's cache instead.
$(KERNEL): $(STAMP)
	$(PY) -m teleop.shared.model.kernel --aot


demo: $(KERNEL)
	$(VENV)/bin/teleop-demo --scenario $(SCENARIO) --duration $(DURATION) --out $(OUT) --viewer save

sim: $(KERNEL)
	$(VENV)/bin/teleop-sim --scenario $(SCENARIO) --out out/sim

# make test runs in three phases, each printing its 15 slowest tests: every test not marked `serial`
# or `timing` on TEST_JOBS pytest-xdist workers; then the `serial` ones (daemons at 1 kHz) on two
# workers, one test module each at a time (--dist loadscope: a module's shared daemon run happens
# once, and at most two runs share the two cores); then the `timing` ones (lateness, latency tails,
# missed ticks, real-time priorities) alone. All phases always run; the target fails if any did.
# TEST_MARKS narrows them (test-fast: no processes of the project). Tests marked `long` (runs worth
# keeping that do not fit make test's 4 minutes) run in test-long.
TEST_JOBS ?= 2
TEST_MARKS ?=
FAST_MARKS := not multiprocess and not soak and not netns and not fuzz
PYTEST := $(PY) -m pytest -q --durations=15
define phase
	echo "== $(1) phase: pytest $(2) -m \"$(3)\""; $(PYTEST) $(2) -m "$(3)" || { rc=$$?; [ $$rc -eq 5 ] || status=1; }; \
	echo "== $(1) phase: $$(( $$(date +%s) - t0 )) s since the start"
endef
define three_phase_pytest
	@status=0; t0=$$(date +%s); \
	$(call phase,parallel,-n $(TEST_JOBS),not serial and not timing and not long$(if $(1), and $(1))); \
	$(call phase,daemon,-n 2 --dist loadscope,serial and not timing and not long$(if $(1), and $(1))); \
	$(call phase,timing,-p no:xdist,timing and not long$(if $(1), and $(1))); \
	exit $$status
endef

test: $(KERNEL)
	$(call three_phase_pytest,$(TEST_MARKS))

# the long runs, alone (CI runs them after make test)
test-long: $(KERNEL)
	@$(PY) -m pytest -q --durations=15 -p no:xdist -m long; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "(no test is marked long)"; rc=0; fi; exit $$rc

test-fuzz: $(KERNEL)
	$(PY) -m pytest -q -m fuzz

test-fast: $(KERNEL)
	$(call three_phase_pytest,$(FAST_MARKS))

# lint, format and types with the locked tools; first, that the lock still matches pyproject.toml.
# mypy reads the package through .venv/mypy/teleop, a link to this folder (the root is the package
# teleop: pyproject.toml's [tool.mypy] says why)
check: check-lock $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	mkdir -p $(VENV)/mypy && ln -sfn ../.. $(VENV)/mypy/teleop
	$(VENV)/bin/mypy

check-lock: $(UV)
	@$(LOCK_CHECK)

# The same checks with the newest releases pyproject allows (ruff and mypy included), in a scratch
# venv (.venv-latest): drift shows here, as a report, before a lock refresh breaks CI. It prints what
# is newer than the lock, then the checks; it fails when a check does.
LATEST := .venv-latest
check-latest: $(UV)
	@echo "== newer than uv.lock (within pyproject's ranges):"
	@$(UV) lock --upgrade --dry-run 2>&1 | grep -E '^(Update|Add|Remove)' || echo "(nothing)"
	@rm -rf $(LATEST) && $(UV) venv --quiet --python $(PYTHON) $(LATEST)
	@VIRTUAL_ENV=$(LATEST) $(UV) pip install --quiet --upgrade --python $(LATEST)/bin/python -e '.[test]'
	@echo "== checks with:" && VIRTUAL_ENV=$(LATEST) $(UV) pip list --python $(LATEST)/bin/python 2>/dev/null \
		| grep -E '^(ruff|mypy|numpy|numba|eclipse-zenoh|pymunk|rerun-sdk|pytest) '
	$(LATEST)/bin/ruff check .
	$(LATEST)/bin/ruff format --check .
	mkdir -p $(VENV)/mypy && ln -sfn ../.. $(VENV)/mypy/teleop
	$(LATEST)/bin/mypy

bench: $(KERNEL)
	$(PY) -m teleop.tools.bench --out docs/BENCHMARKS.md

soak: $(KERNEL)
	$(VENV)/bin/teleop-soak --duration $(DURATION) --profile jitter-loss --out out/soak

clean:
	rm -rf out .pytest_cache .mypy_cache .ruff_cache $(LATEST)
