# branchpilot — two commands after the clone: `make demo` and `make test`.
# Each target creates what it needs; re-running is fast when nothing changed.
SHELL := /bin/bash
.DEFAULT_GOAL := help

# pyenv shims exist for every version but only run the selected one: look in pyenv's versions first.
PY311 ?= $(shell ls -d $(HOME)/.pyenv/versions/3.11*/bin/python3.11 2>/dev/null | tail -n 1 | grep . || command -v python3.11)
PY38  ?= $(shell ls -d $(HOME)/.pyenv/versions/3.8*/bin/python3.8 2>/dev/null | tail -n 1 | grep . || command -v python3.8)
VENV   := .venv
VENV38 := .venv38
STAMP   := $(VENV)/.installed
STAMP38 := $(VENV38)/.installed
# torch is pinned and installed first, alone: letting pip choose would fetch a multi-GB CUDA build.
TORCH := torch==2.13.0
PYTEST_ARGS ?=

.PHONY: help setup setup38 browser streams demo test test-slow test-fast test38 bench results lint clean

help:
	@echo "make demo   - set up .venv and drive the bundled model through the simulated town"
	@echo "make test   - set up .venv and .venv38 and run all tests (+ the on-vehicle subset on Python 3.8)"
	@echo "make bench  - run the benchmarks, writing bench/results/latest.{json,md}"
	@echo "make results - rebuild docs/results.md from the stored benchmark reports (experiments/reports/)"
	@echo "make lint   - ruff over the code, mypy over the on-vehicle packages (CI runs it before make test)"
	@echo "make browser - install Debian's chromium + chromium-driver for the browser tests (as root)"
	@echo "make streams - install Debian's ffmpeg and GStreamer RTSP server for the camera stream tests (as root)"

$(STAMP): pyproject.toml
	@test -n "$(PY311)" || { echo "make: error: Python 3.11 not found: install it (pyenv install 3.11) or pass PY311=/path/to/python3.11" >&2; exit 1; }
	test -x $(VENV)/bin/python || $(PY311) -m venv $(VENV)
	$(VENV)/bin/python -m pip install -q --upgrade pip
	$(VENV)/bin/python -m pip install -q $(TORCH)
	$(VENV)/bin/python -m pip install -q -e '.[train,sim,dev]'
	@# MAVProxy (dev) requires opencv-python, which writes the same cv2/ folder as the core's opencv-python-headless,
	@# file by file: keep the headless one alone (MAVProxy's non-interactive use needs no OpenCV window).
	$(VENV)/bin/python -m pip uninstall -q -y opencv-python
	$(VENV)/bin/python -m pip install -q --force-reinstall --no-deps "opencv-python-headless==$$($(VENV)/bin/python -c 'from importlib.metadata import version; print(version("opencv-python-headless"))')"
	@$(VENV)/bin/python -c 'import torch; assert torch.__version__.startswith("2.13.0"), torch.__version__'
	touch $@

$(STAMP38): pyproject.toml
	@test -n "$(PY38)" || { echo "make: error: Python 3.8 not found for the on-vehicle tests: install it (pyenv install 3.8) or pass PY38=/path/to/python3.8" >&2; exit 1; }
	test -x $(VENV38)/bin/python || $(PY38) -m venv $(VENV38)
	$(VENV38)/bin/python -m pip install -q --upgrade pip
	$(VENV38)/bin/python -m pip install -q -e '.[vehicle-test]'
	@! $(VENV38)/bin/python -c 'import torch' 2>/dev/null || { echo "make: error: torch is importable in $(VENV38): the vehicle venv must not have it" >&2; exit 1; }
	touch $@

setup: $(STAMP)
setup38: $(STAMP38)

# The browser tests (tests/web) drive the pages in Debian's headless Chromium. Installed where missing when
# this runs as root with apt-get (CI); anywhere else the tests skip, naming this target.
browser:
	@if command -v chromium >/dev/null && command -v chromedriver >/dev/null; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  echo "make: installing chromium + chromium-driver for the browser tests"; \
	  { apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium chromium-driver; } >/dev/null \
	    || echo "make: warning: could not install chromium (tests/web will skip)" >&2; \
	else echo "make: note: chromium/chromedriver missing and not root: tests/web will skip (sudo make browser)" >&2; fi

# The camera stream tests (tests/inference/test_camera_streams.py) take their streams from Debian's ffmpeg and
# GStreamer RTSP server (run by Debian's python3 with python3-gi). Installed like chromium above; else they skip.
STREAM_PKGS := ffmpeg python3-gi gir1.2-gst-rtsp-server-1.0 gstreamer1.0-plugins-base gstreamer1.0-plugins-good \
  gstreamer1.0-plugins-ugly
STREAM_CHECK := import gi; gi.require_version('Gst', '1.0'); gi.require_version('GstRtspServer', '1.0'); \
  from gi.repository import Gst; Gst.init(None); assert Gst.ElementFactory.find('x264enc')
streams:
	@if command -v ffmpeg >/dev/null && /usr/bin/python3 -c "$(STREAM_CHECK)" 2>/dev/null; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  echo "make: installing ffmpeg + gst-rtsp-server for the camera stream tests"; \
	  { apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q $(STREAM_PKGS); } >/dev/null \
	    || echo "make: warning: could not install $(STREAM_PKGS) (the stream tests will skip)" >&2; \
	else echo "make: note: ffmpeg/gst-rtsp-server missing and not root: the stream tests will skip (sudo make streams)" >&2; fi

demo: $(STAMP)
	$(VENV)/bin/drive --sim

# Tests marked slow (each has a faster test of the same behaviour) stay out of make test to keep CI under
# 30 minutes; make test-slow runs them.
test: $(STAMP) $(STAMP38) browser streams
	$(VENV)/bin/python -m pytest -m "not slow" $(PYTEST_ARGS)
	$(MAKE) --no-print-directory test38

test-slow: $(STAMP) $(STAMP38)
	$(VENV)/bin/python -m pytest -m slow $(PYTEST_ARGS)
	$(VENV38)/bin/python -m pytest -p no:cacheprovider tests/deploy -m "slow and not needs_torch" $(PYTEST_ARGS)

# The on-vehicle runtime on the TX2's Python (3.8) with only the core dependencies.
test38: $(STAMP38)
	$(VENV38)/bin/python -m pytest -p no:cacheprovider tests/firmware_bridge tests/inference tests/deploy \
	  tests/faults/test_round2_drive.py tests/faults/test_model_metadata.py tests/faults/test_fuzz_metadata.py \
	  tests/finetune/test_cli_without_torch.py tests/finetune/test_progress.py tests/finetune/test_select.py \
	  -m "not needs_torch and not slow" $(PYTEST_ARGS)

test-fast: $(STAMP)
	$(VENV)/bin/python -m pytest -x -m "not slow and not e2e" $(PYTEST_ARGS)

bench: $(STAMP)
	$(VENV)/bin/python -m bench.run

# docs/results.md from the stored benchmark reports (experiments/reports/); experiments/bench_cil_sim.sh
# reruns the run of record and then this.
results: $(STAMP)
	$(VENV)/bin/python -m experiments.results

# ruff over everything (function complexity at most 15 in inference/ and finetune/: pyproject's mccabe), and
# mypy over the on-vehicle packages (firmware_bridge, inference, deploy: pyproject's [tool.mypy]).
lint: $(STAMP)
	$(VENV)/bin/ruff check firmware_bridge inference models finetune sitl deploy tests bench
	$(VENV)/bin/mypy

clean:
	rm -rf $(VENV) $(VENV38) .pytest_cache .ruff_cache .mypy_cache *.egg-info
