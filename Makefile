# twister_jax: `make train` and `make test` create the environment when it is missing.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# Headless EGL rendering for the DeepMind Control Suite (Mesa on a CPU, the NVIDIA driver on a GPU).
APT_PACKAGES := libegl1 libopengl0 libgl1-mesa-dri
HAS_GPU := $(shell nvidia-smi -L >/dev/null 2>&1 && echo 1)
ifeq ($(HAS_GPU),1)
JAX_EXTRA := "jax[cuda13]>=0.10,<0.12"
endif
TRAIN_ARGS ?= $(if $(HAS_GPU),--env atari:pong,--env builtin:catch --preset debug)
export MUJOCO_GL ?= egl

.PHONY: install test test-all lint train system-deps clean

$(STAMP): pyproject.toml
	@$(MAKE) --no-print-directory system-deps
	@$(PYTHON) -c 'import sys; sys.exit(not (3, 11) <= sys.version_info[:2] < (3, 13))' || { \
	  echo "error: $(PYTHON) is $$($(PYTHON) -V 2>&1); twister_jax needs Python 3.11 or 3.12" \
	       "(e.g. make PYTHON=python3.12 ...)" >&2; exit 1; }
	$(PYTHON) -m venv $(VENV) || { echo "error: $(PYTHON) -m venv failed; on Debian/Ubuntu" \
	  "install python3-venv" >&2; exit 1; }
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]' $(JAX_EXTRA)
	@touch $(STAMP)

install:
	@rm -f $(STAMP)
	@$(MAKE) --no-print-directory $(STAMP)

system-deps:
	@if [ -e /usr/lib/x86_64-linux-gnu/libEGL.so.1 ] || [ -e /usr/lib/aarch64-linux-gnu/libEGL.so.1 ]; then :; \
	elif command -v apt-get >/dev/null && [ "$$(id -u)" = 0 ]; then \
	  echo "installing $(APT_PACKAGES) for headless rendering"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $(APT_PACKAGES) >/dev/null; \
	else echo "warning: libEGL not found; install $(APT_PACKAGES) for dmc:* environments" >&2; fi

# Two workers: most tests are bound by XLA compilation, which is single-threaded. Tests (and
# xdist_groups) are handed out a few at a time in order, longest first (tests/conftest.py), and
# the tests that share a compiled agent run in one group. `test-all` adds the tests marked `extra` (kept
# out of `test` for time).
PYTEST_WORKERS := -n 2 --dist loadgroup --no-loadscope-reorder

test: $(STAMP)
	$(PY) -m pytest tests $(PYTEST_WORKERS) -m "not extra"

test-all: $(STAMP)
	$(PY) -m pytest tests $(PYTEST_WORKERS)

lint: $(STAMP)
	$(VENV)/bin/ruff check src tests experiments

train: $(STAMP)
	$(PY) -m twister_jax.train $(TRAIN_ARGS)

clean:
	rm -rf $(VENV) build src/*.egg-info .pytest_cache .ruff_cache
