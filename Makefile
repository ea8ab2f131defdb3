# Two entry points for a fresh machine: `make demo` (main job) and `make test` (test suite).
# Both bootstrap .venv/ idempotently: system libraries open3d needs, torch (CPU wheel) first, then the package
# with every extra (.[dev]); the exact versions come from constraints.txt (setup.cfg holds the ranges).
VENV := .venv
PY := $(VENV)/bin/python
PIP_FLAGS := -q --disable-pip-version-check -c constraints.txt
STAMP := $(VENV)/.installed
# The core install alone (torch, kornia, numpy, pillow, tqdm): `make test-core` checks that it works.
CORE_VENV := .venv-core
SYSLIBS := libusb-1.0-0 libvulkan1 mesa-vulkan-drivers
# Extra pip options for torch where no CPU wheel is on pip's --find-links, e.g.
#   make test TORCH_PIP="--index-url https://download.pytorch.org/whl/cpu"
TORCH_PIP ?=

.PHONY: demo test test-core lint bench clean-venv

$(STAMP): setup.cfg pyproject.toml constraints.txt
	@missing=""; for p in $(SYSLIBS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing) >/dev/null \
	      || { echo "could not install:$$missing"; exit 1; }; \
	  else echo "rmvsnet needs the system packages:$$missing (open3d). Run: sudo apt-get install$$missing"; exit 1; fi; \
	fi
	@[ -x $(PY) ] || python3 -m venv $(VENV)
	$(PY) -m pip install $(PIP_FLAGS) $(TORCH_PIP) torch
	$(PY) -m pip install $(PIP_FLAGS) -e '.[dev]'
	@touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/rmvsnet demo -o demo_out

test: $(STAMP)
	$(PY) -m pytest -q
	@$(MAKE) --no-print-directory test-core

# A venv with only the core dependencies (no system site-packages) and rmvsnet installed from a wheel built
# from this tree (package data included), then tests/core_install_check.py run in isolated mode (-I: the
# checkout is not on sys.path). The dependencies are installed once; rmvsnet is reinstalled on every run.
$(CORE_VENV)/.installed: setup.cfg pyproject.toml constraints.txt
	@[ -x $(CORE_VENV)/bin/python ] || python3 -m venv $(CORE_VENV)
	$(CORE_VENV)/bin/python -m pip install $(PIP_FLAGS) $(TORCH_PIP) torch
	$(CORE_VENV)/bin/python -m pip install $(PIP_FLAGS) .
	@touch $@

test-core: $(CORE_VENV)/.installed
	$(CORE_VENV)/bin/python -m pip install $(PIP_FLAGS) --no-deps --no-build-isolation --force-reinstall .
	cd / && $(CURDIR)/$(CORE_VENV)/bin/python -I $(CURDIR)/tests/core_install_check.py

lint: $(STAMP)
	$(VENV)/bin/ruff check rmvsnet tests benchmarks

clean-venv:
	rm -rf $(VENV) $(CORE_VENV)
