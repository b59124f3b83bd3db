# The two commands of the README:  `make demo`  and  `make test`.
# Both create .venv on first use (one pip command, so the resolver cannot upgrade numpy).

PYTHON ?= python3
# libgomp threads spin while they wait; on a busy 2-core machine that made CPU training 20x slower
# (measured: 4.5 s vs 0.23 s per iteration). PASSIVE makes them sleep instead.
export OMP_WAIT_POLICY ?= PASSIVE
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.mvsa-splat-installed

# torch/torchvision first in the same resolve: on this machine class pip takes them from local
# files; open3d 0.20.0 needs the system libusb and its ScalableTSDFVolume returns empty meshes.
PIP_REQUIREMENTS := torch==2.14.1 torchvision==0.29.1 nerfstudio==1.1.5 open3d==0.19.0 \
	"numpy<2" "pandas<3" trimesh opencv-python-headless scikit-image numba pytest

.PHONY: demo test setup system-deps tool-deps clean-venv

setup: $(STAMP)

$(STAMP): pyproject.toml
	@$(MAKE) --no-print-directory system-deps
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade "pip>=23"
	$(PY) -m pip install $(PIP_REQUIREMENTS) -e .
	touch $@

# Shared libraries open3d's wheel links against (absent on minimal Debian images).
system-deps:
	@if ! ldconfig -p | grep -q libgomp.so.1 || ! ldconfig -p | grep -q libGL.so.1; then \
		if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
			apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libgomp1 libgl1 libegl1 >/dev/null; \
		else echo "open3d needs libgomp1 and libgl1: install them with your package manager"; fi; \
	fi

# Programs the tests drive, checked on every `make test` (cheap): headless Chromium loads the
# nerfstudio viewer (tests/test_viewer_browser.py), and ns-render refuses to start without ffmpeg.
TOOL_DEPS := chromium ffmpeg
tool-deps:
	@missing=""; for p in $(TOOL_DEPS); do command -v $$p >/dev/null || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
		if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
			echo "installing$$missing with apt"; \
			apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null; \
		else echo "the viewer and ns-render tests need$$missing: install it with your package manager (Debian: apt-get install$$missing)"; fi; \
	fi

demo: $(STAMP)
	$(PY) -m mvsa_splat demo

test: $(STAMP) tool-deps
	$(PY) -m pytest -q

clean-venv:
	rm -rf $(VENV)
