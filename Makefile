# Every target creates .venv if it is missing, installs the dependencies,
# builds mfdgeo._C in place, then runs.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
DEPS_STAMP := $(VENV)/.deps-installed
BUILD_STAMP := $(VENV)/.mfdgeo-built
REQUIREMENTS := $(VENV)/requirements.txt
CSRC := $(wildcard csrc/*.cpp csrc/*.h)
# The dependencies and the build, test, dev, video and export extras, read
# from pyproject.toml (the suite tests the video and ONNX paths too).
READ_REQUIREMENTS := import tomllib; p = tomllib.load(open("pyproject.toml", "rb"))["project"]; \
	print("\n".join(p["dependencies"] + [r for k in ("build", "test", "dev", "video", "export") \
	for r in p["optional-dependencies"][k]]))

.PHONY: all setup build test test-fast demo reproduce bench bench-train lint format clean

all: test

$(PY):
	$(PYTHON) -m venv $(VENV)

# torch first, by its exact version: this machine has a local CPU build of it,
# and an unpinned torch would pull a CUDA build.
$(DEPS_STAMP): pyproject.toml | $(PY)
	$(PIP) install --quiet --upgrade pip
	$(PIP) install --quiet torch==2.13.0
	$(PY) -c '$(READ_REQUIREMENTS)' > $(REQUIREMENTS)
	$(PIP) install --quiet -r $(REQUIREMENTS)
	touch $@

$(BUILD_STAMP): $(DEPS_STAMP) $(CSRC) setup.py mfdgeo/ops/_build_flags.py
	$(PIP) install --quiet --no-build-isolation --no-deps -e .
	touch $@

setup: $(DEPS_STAMP)

build: $(BUILD_STAMP)

# One test process per core (at most 4: each holds torch and its data), each
# test file in one process (its module fixtures are made once), one thread
# each: two processes of two OpenMP threads on two cores run far slower than
# two of one. Tests that time or compare thread counts set their own.
TEST_WORKERS ?= $(shell $(PYTHON) -c 'import os; print(min(4, os.cpu_count() or 1))')
PYTEST := OMP_NUM_THREADS=1 $(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile

test: $(BUILD_STAMP)
	$(PYTEST) tests

# The suite without the tests marked slow (@pytest.mark.slow in the test files).
test-fast: $(BUILD_STAMP)
	$(PYTEST) -m "not slow" tests

# The paper's four stages on synthetic data (generated if missing), with a
# report: a short run, 5 to 9 minutes on 2 cores (measured on one machine,
# estimated from the step times of a slower one).
demo: $(BUILD_STAMP)
	$(PY) -m mfdgeo.cli.pipeline --preset demo --data_path data/demo --log_dir runs/demo

# The same with longer schedules and the ablation (Table 4), three seeds of
# every row (measured: 1 h 24 min on 2 cores, docs/results.md).
reproduce: $(BUILD_STAMP)
	$(PY) -m mfdgeo.cli.pipeline --preset full --data_path data/full --log_dir runs/full

bench: $(BUILD_STAMP)
	$(PY) -m benchmarks.costvolume
	$(PY) -m benchmarks.backproject_warp
	$(PY) -m benchmarks.ssim
	$(PY) -m benchmarks.photometric_error

# A training step of each recipe and B = 1 inference against ManyDepth's
# formulation, with the profile: about 12 minutes on 2 cores.
bench-train: $(BUILD_STAMP)
	$(PY) -m benchmarks.train_step --profile
	$(PY) -m benchmarks.inference

lint: $(DEPS_STAMP)
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(VENV)/bin/clang-format --dry-run -Werror $(CSRC)

format: $(DEPS_STAMP)
	$(PY) -m ruff format .
	$(VENV)/bin/clang-format -i $(CSRC)

clean:
	rm -rf build *.egg-info mfdgeo/_C*.so $(BUILD_STAMP)
