# Every target builds its own virtual environment from pyproject.toml, so a fresh clone needs nothing else.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test bench clean

# numba compiles the motion core's and the drive bus's kernels into their caches (__pycache__) when
# they are first imported: once here, before the server or the tests start many processes at once.
# A kernel's cache knows only its own file's age, and some call kernels or read constants of other
# files (the S-curve's step calls time_to_stop's): so when any file with a kernel changes, every
# kernel cache goes, and all are compiled anew.
KERNEL_SOURCES := $(shell grep -rl --include='*.py' 'numba' printserver)
KERNELS := $(VENV)/.kernels

$(KERNELS): $(STAMP) $(KERNEL_SOURCES)
	find printserver -name '*.nbi' -delete -o -name '*.nbc' -delete
	$(BIN)/python -c "import printserver.worker.machine, printserver.drivers.ur_inverse"
	touch $(KERNELS)

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	# uv installs the same packages from the same index as pip, in a third of the time.
	$(BIN)/pip install -q uv
	$(BIN)/uv pip install -q --python $(BIN)/python -e '.[test]'
	touch $(STAMP)

run: $(KERNELS)
	$(BIN)/printserver serve

test: $(KERNELS)
	$(BIN)/python -m pytest -q -n 2 --dist worksteal

bench: $(KERNELS)
	for b in tests/bench/*.py; do $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) .pytest_cache spool
