# Every target creates .venv if it is missing, installs the dependencies,
# builds mfdgeo._C in place, then runs.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
DEPS_STAMP := $(VENV)/.deps-installed
BUILD_STAMP := $(VENV)/.mfdgeo-built
CSRC := $(wildcard csrc/*.cpp csrc/*.h)

.PHONY: all setup build test demo bench lint clean

all: test

$(PY):
	$(PYTHON) -m venv $(VENV)

$(DEPS_STAMP): pyproject.toml | $(PY)
	$(PIP) install --quiet --upgrade pip
	$(PIP) install --quiet torch==2.13.0
	$(PIP) install --quiet "setuptools>=64" wheel pybind11 ninja numpy tqdm Pillow pytest hypothesis ruff
	touch $@

$(BUILD_STAMP): $(DEPS_STAMP) $(CSRC) setup.py mfdgeo/ops/_build_flags.py
	$(PIP) install --quiet --no-build-isolation --no-deps -e .
	touch $@

setup: $(DEPS_STAMP)

build: $(BUILD_STAMP)

test: $(BUILD_STAMP)
	$(PY) -m pytest -q tests

demo: $(BUILD_STAMP)
	$(PY) -m train.demo

bench: $(BUILD_STAMP)
	$(PY) benchmarks/costvolume.py
	$(PY) benchmarks/warp.py
	$(PY) benchmarks/ssim.py

lint: $(DEPS_STAMP)
	$(PY) -m ruff check .

clean:
	rm -rf build *.egg-info mfdgeo/_C*.so $(BUILD_STAMP)
