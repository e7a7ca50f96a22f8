# Set-up is idempotent: system libraries are installed only if missing, the virtual environment
# is rebuilt only when setup.py changes.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
# libusb/libgomp: open3d's shared library; EGL + Mesa DRI: headless MuJoCo rendering.
APT_PACKAGES := libusb-1.0-0 libgomp1 libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libglx-mesa0
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

# Test processes (pytest-xdist): compiles are single-threaded, so 2 on a 2-core machine pays.
TEST_WORKERS ?= 2
PYTEST := $(PY) -m pytest -q --durations=15 -n $(TEST_WORKERS) --dist loadgroup --no-loadscope-reorder

DEMO_PRESET ?= tabletop
DEMO_FRAMES ?= 60
DEMO_DATA   ?= data/$(DEMO_PRESET)
DEMO_RUN    ?= runs/$(DEMO_PRESET)

.PHONY: setup system-packages demo test test-fast
setup: system-packages $(VENV)/.installed

system-packages:
	@missing=""; for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing system packages:$$missing"; \
	  $(SUDO) apt-get update -qq && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq $$missing; \
	fi

$(VENV)/.installed: setup.py
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test,viewer,batch]'
	touch $@

demo: setup
	$(PY) tools/generate_scene.py --preset $(DEMO_PRESET) --frames $(DEMO_FRAMES) --out $(DEMO_DATA) --seed 0
	$(PY) tools/reconstruct.py $(DEMO_DATA)/seq0 --out $(DEMO_RUN) --backend cpu --preset fast --seed 0 --overwrite
	$(PY) tools/evaluate.py $(DEMO_RUN) --gt $(DEMO_DATA)
	@echo "scene: $(DEMO_DATA)   reconstruction and evaluation: $(DEMO_RUN)"

test: setup
	$(PYTEST) tests

test-fast: setup
	$(PYTEST) -m "not slow" tests
