# btfcap: two commands set everything up on a fresh Debian machine.
#   make demo   simulated capture -> processing -> reconstruction -> exported BTF
#   make test   lint, layering contract, types, the whole test suite, and the package test
#               (make package-test: the wheel installed in fresh venvs, run outside the checkout)
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
INTEROP := .venv-interop
INTEROP_STAMP := $(INTEROP)/.installed
TORCH_STAMP := $(VENV)/.torch-installed
# Debian packages the tests need: libusb for pyusb, Xvfb and Qt's xcb libraries for real windows,
# socat for serial-port pairs.
DEB_PACKAGES := libusb-1.0-0 xvfb xauth libxcb-icccm4 libxcb-keysyms1 libxcb-image0 \
	libxcb-render-util0 libxcb-xkb1 libxkbcommon-x11-0 libxcb-cursor0 libxcb-randr0 \
	libxcb-shape0 libxcb-xinerama0 libegl1 libgl1 libfontconfig1 libdbus-1-3 socat
PYTEST_ARGS ?=

.PHONY: demo test package-test lint deps debs screenshots bench clean

demo: $(STAMP)
	$(VENV)/bin/btfcap demo

test: debs $(STAMP) $(INTEROP_STAMP) $(TORCH_STAMP)
	$(VENV)/bin/ruff check app rig processing tests benchmarks tools
	$(VENV)/bin/lint-imports
	$(VENV)/bin/mypy
	QT_QPA_PLATFORM=offscreen $(VENV)/bin/pytest -n auto --durations=15 $(PYTEST_ARGS)
	$(MAKE) --no-print-directory package-test

# The package as a user installs it: sdist + wheel, the wheel in fresh venvs (no extras, then each
# extra), the installed btfcap run from an empty folder outside the checkout (tools/package_test.sh).
package-test: debs $(STAMP)
	PYTHON=$(PYTHON) BUILD_PYTHON=$(PY) bash tools/package_test.sh

lint: $(STAMP)
	$(VENV)/bin/ruff check app rig processing tests benchmarks tools
	$(VENV)/bin/lint-imports
	$(VENV)/bin/mypy

bench: $(STAMP)
	$(VENV)/bin/btfcap bench

screenshots: debs $(STAMP)
	$(PY) tools/screenshots.py --out screenshots

deps: $(STAMP)

# Install the Debian packages that are missing (as root, or through sudo when it is available).
debs:
	@missing=""; for p in $(DEB_PACKAGES); do \
	  dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q "install ok installed" || missing="$$missing $$p"; \
	done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  if [ "$$(id -u)" = 0 ]; then SUDO=""; elif command -v sudo >/dev/null; then SUDO="sudo"; \
	  else echo "error: need root or sudo to install:$$missing" >&2; exit 1; fi; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

# The GPU path (--device cuda) is tested on the CPU build of PyTorch (~200 MB, from PyTorch's own
# index, tried once: the plain PyPI wheel, the CUDA build, is the fallback where that index cannot
# be reached). Only the tests need it.
$(TORCH_STAMP): $(STAMP)
	$(PY) -m pip install -q --retries 0 --timeout 20 --index-url https://download.pytorch.org/whl/cpu "torch>=2.2" \
	  || $(PY) -m pip install -q "torch>=2.2"
	touch $(TORCH_STAMP)

# btf-extractor 1.7 (the public reader of Bonn BTF files) needs numpy<2; it lives in its own small
# environment and the interoperability test calls it in a subprocess.
$(INTEROP_STAMP):
	test -x $(INTEROP)/bin/python || $(PYTHON) -m venv $(INTEROP)
	$(INTEROP)/bin/python -m pip install -q --upgrade pip
	$(INTEROP)/bin/python -m pip install -q "numpy>=1.19,<2" "cython<3" poetry-core setuptools wheel
	$(INTEROP)/bin/python -m pip install -q --no-build-isolation btf-extractor==1.7.0
	touch $(INTEROP_STAMP)

clean:
	rm -rf $(VENV) $(INTEROP) .pytest_cache .ruff_cache .mypy_cache
