# Every target builds its own virtual environment from pyproject.toml, so a fresh clone needs nothing else.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test bench clean

# numba's kernels compiled into their caches once, before the server or the tests start many
# processes at once, and again when a file with a kernel changed (printserver/kernels.py says why).
KERNELS := $(BIN)/python -m printserver.kernels

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	# uv installs the same packages from the same index as pip, in a third of the time.
	$(BIN)/pip install -q uv
	$(BIN)/uv pip install -q --python $(BIN)/python -e '.[test]'
	touch $(STAMP)

run: $(STAMP)
	$(KERNELS)
	$(BIN)/printserver serve

test: $(STAMP)
	$(KERNELS)
	$(BIN)/python -m pytest -q -n 2 --dist worksteal

bench: $(STAMP)
	$(KERNELS)
	for b in tests/bench/*.py; do $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) .pytest_cache spool
