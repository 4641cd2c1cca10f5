# One venv for the project; a second, Python 3.12 venv only for the
# naive-cartographer reference library used by comparison tests/benchmarks.
PYTHON  ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
KSTAMP  := $(VENV)/.kernels
KERNELS := fnc_service/model/kernels/transition_kernels.py fnc_service/model/kernels/model_kernels.py \
           fnc_service/model/kernels/wire_kernels.py \
           fnc_service/model/kernels/build.py tools/build_kernels.py

.PHONY: serve test check bench setup clean chromium

setup: $(STAMP) $(KSTAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test,plot]'
	touch $(STAMP)

# AOT-compiled kernels (no numba import at run time), rebuilt when their sources change;
# if the build fails the numba JIT takes over, so setup never fails on it.
$(KSTAMP): $(STAMP) $(KERNELS)
	$(BIN)/python tools/build_kernels.py || true
	touch $(KSTAMP)

# Run the daemon on its embedded default (router on tcp/127.0.0.1:7447, data in ./var), or
# with any of: make serve PORT=7500 DATA=/tmp/fnc ID=lab CONFIG=deploy/fnc-service.toml
# ARGS='--log-level debug' (a variable left out keeps the config's or the default value).
SERVE_ARGS = $(if $(CONFIG),--config $(CONFIG)) $(if $(PORT),--listen tcp/127.0.0.1:$(PORT)) \
	$(if $(DATA),--data-dir $(DATA)) $(if $(ID),--id $(ID)) $(ARGS)
serve: setup
	$(BIN)/fnc-service serve $(strip $(SERVE_ARGS))

# Headless Chromium for the web console's browser tests (Debian's package; Playwright,
# from the test extra, drives it). Nothing happens when it is already installed.
chromium:
	@command -v chromium >/dev/null 2>&1 || { \
		echo "installing chromium (apt-get) for the browser tests"; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium \
		|| { echo "could not install chromium: run 'apt-get install -y chromium' as root" >&2; \
		     exit 1; }; }

# Lint and format check (ruff) and type check (mypy; what it checks is set in pyproject.toml
# [tool.mypy]). `ruff format .` fixes the format.
check: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

# The whole test suite, exactly what CI runs: lint and type check first, then pytest in
# TEST_WORKERS processes (pytest-xdist; all tests of a file run in one of them, so a
# module's shared daemons stay shared): 2, the machine's cores; TEST_WORKERS=1 runs one
# process (about 10 minutes on the 2-core VM, against about 6.5 with 2).
TEST_WORKERS ?= 2
test: setup check chromium
	$(BIN)/python tools/ref_env.py --ensure || true
	$(BIN)/python -m pytest $(if $(filter 1,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadfile)

bench: setup
	$(BIN)/python tools/ref_env.py --ensure || true
	$(BIN)/python bench/bench_model.py

clean:
	rm -rf $(VENV) .venv-ref var
