# fovden quick start: `make demo` runs the main job, `make test` the whole test suite.
# Both create .venv and install what is missing (scripts/setup.sh).
VENV ?= .venv
PY := $(VENV)/bin/python
export DRJIT_LIBLLVM_PATH ?= /usr/lib/x86_64-linux-gnu/libLLVM-19.so

.PHONY: setup demo test bench clean

$(VENV)/.installed: pyproject.toml scripts/setup.sh
	VENV=$(VENV) bash scripts/setup.sh

# make test also installs the test-only things: the viewer's web server, chromium + its driver.
$(VENV)/.installed-test: pyproject.toml scripts/setup.sh
	VENV=$(VENV) bash scripts/setup.sh --test

setup: $(VENV)/.installed

demo: $(VENV)/.installed
	$(VENV)/bin/fovden demo --out demo_out

# make test also creates $(VENV)/blender, a second venv with Blender's bpy (~1 GB; Python 3.11,
# numpy < 2) for tests/test_blender.py: its own interpreter, as fovden's $(VENV) has numpy 2 (inside
# $(VENV), so git and the docs-link test ignore it and make clean removes it). Never fatal: where
# bpy cannot be installed those tests skip. BLENDER_PY: a Python 3.11 to build it with.
BLENDER_VENV ?= $(VENV)/blender
BLENDER_PY ?= python3.11
$(BLENDER_VENV)/.installed:
	@{ { [ -x $(BLENDER_VENV)/bin/python ] || $(BLENDER_PY) -m venv $(BLENDER_VENV); } \
	  && $(BLENDER_VENV)/bin/python -m pip install -q "bpy==5.0.1" \
	  && $(BLENDER_VENV)/bin/python -c "import bpy" && touch $@; } \
	  || echo "[setup] warning: bpy==5.0.1 not installed in $(BLENDER_VENV) (needs Python 3.11, BLENDER_PY=...); tests/test_blender.py will skip"

test: $(VENV)/.installed-test $(BLENDER_VENV)/.installed
	FOVDEN_BLENDER_PYTHON="$${FOVDEN_BLENDER_PYTHON:-$(abspath $(BLENDER_VENV))/bin/python}" $(PY) -m pytest -q tests

bench: $(VENV)/.installed
	$(VENV)/bin/fovden bench --width 1920 --height 1080

clean:
	rm -rf $(VENV) demo_out .pytest_cache
