# Two commands do all set-up on a fresh machine: `make demo` and `make test`.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
export PYOPENGL_PLATFORM ?= egl

.PHONY: demo test test-numeric venv clean bench

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/pointuv bench --config configs/toy.yaml --out runs/toy --report reports/toy

# The suite in two worker processes (pytest-xdist), a test file to a worker: a test uses one
# torch thread, so two workers use a 2-core machine. Files go out in collection order, which
# tests/conftest.py starts with the files holding `slow` tests (xdist's default would order them
# by test count and leave the long end-to-end files for last).
test: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder tests

# The tests that compare two float computations (pytest marker `numeric`), under every
# ATEN_CPU_CAPABILITY this CPU supports and 1 and 2 threads; fails on a margin below 10x.
test-numeric: $(STAMP)
	$(BIN)/python tests/numeric_margins.py

bench: $(STAMP)
	$(BIN)/python benchmarks/prepare.py
	$(BIN)/python benchmarks/eval.py
	$(BIN)/python benchmarks/model.py
	$(BIN)/python benchmarks/methods.py

clean:
	rm -rf $(VENV) runs
