# One venv for the project; a second, Python 3.12 venv only for the
# naive-cartographer reference library used by comparison tests/benchmarks.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: serve test bench setup ref clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	# AOT kernels (no numba import at run time); if the build fails the JIT takes over
	$(BIN)/python tools/build_kernels.py || true
	touch $(STAMP)

# Run the daemon on its embedded default (router on tcp/127.0.0.1:7447, data in ./var).
serve: $(STAMP)
	$(BIN)/fnc-service serve

# The whole test suite, exactly what CI runs.
test: $(STAMP)
	$(BIN)/python tools/ref_env.py --ensure || true
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/python tools/ref_env.py --ensure || true
	$(BIN)/python bench/bench_model.py

clean:
	rm -rf $(VENV) .venv-ref var
