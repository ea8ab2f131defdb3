# Two entry points for a fresh machine: `make demo` (main job) and `make test` (test suite).
# Both bootstrap .venv/ idempotently: system libraries open3d needs, torch==2.13.0 (CPU wheel) first,
# then the package with its pinned stack.
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
SYSLIBS := libusb-1.0-0 libvulkan1 mesa-vulkan-drivers

.PHONY: demo test lint bench clean-venv

$(STAMP): setup.cfg pyproject.toml
	@missing=""; for p in $(SYSLIBS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing) >/dev/null \
	      || { echo "could not install:$$missing"; exit 1; }; \
	  else echo "rmvsnet needs the system packages:$$missing (open3d). Run: sudo apt-get install$$missing"; exit 1; fi; \
	fi
	@[ -x $(PY) ] || python3 -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check torch==2.13.0
	$(PY) -m pip install -q --disable-pip-version-check -e '.[dev]'
	@touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/rmvsnet demo -o demo_out

test: $(STAMP)
	$(PY) -m pytest -q

lint: $(STAMP)
	$(VENV)/bin/ruff check rmvsnet tests benchmarks

clean-venv:
	rm -rf $(VENV)
