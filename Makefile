# endofuse: the two README commands (`make demo`, `make test`) and their helpers.
PY      ?= python3
VENV    := .venv
VPY     := $(VENV)/bin/python
STAMP   := $(VENV)/.installed
OUT     ?= out/demo

.PHONY: setup sysdeps demo test bench lint format clean

# Create the virtual environment and install the package with its dev extra (once per change of pyproject.toml).
$(STAMP): pyproject.toml
	@test -x $(VPY) || $(PY) -m venv $(VENV)
	$(VPY) -m pip install -q --upgrade pip
	$(VPY) -m pip install -q -e '.[dev]'
	@touch $(STAMP)

# open3d needs libusb-1.0; the live-stream tests use ffmpeg. Install them with apt-get when root, else say how.
sysdeps:
	@missing=""; \
	ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || missing="$$missing libusb-1.0-0"; \
	command -v ffmpeg >/dev/null 2>&1 || missing="$$missing ffmpeg"; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = "0" ]; then \
	    echo "installing system packages:$$missing"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null; \
	  else \
	    echo "missing system packages:$$missing -- run: sudo apt-get install -y$$missing"; exit 1; \
	  fi; \
	fi

setup: sysdeps $(STAMP)

demo: setup
	$(VENV)/bin/endofuse run --out $(OUT) --overwrite --rerun $(OUT)/demo.rrd
	$(VENV)/bin/endofuse eval traj $(OUT)/trajectory.tum recordings/default/groundtruth.tum --align se3

test: setup
	$(VPY) -m pytest -q tests

bench: setup
	$(VPY) -m bench.run_all

lint: setup
	$(VENV)/bin/ruff format --check engine frontends texture tests bench
	$(VENV)/bin/ruff check engine frontends texture tests bench

format: setup
	$(VENV)/bin/ruff format engine frontends texture tests bench
	$(VENV)/bin/ruff check --fix engine frontends texture tests bench

clean:
	rm -rf out .pytest_cache
