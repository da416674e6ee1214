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

test: $(VENV)/.installed-test
	$(PY) -m pytest -q tests

bench: $(VENV)/.installed
	$(VENV)/bin/fovden bench --width 1920 --height 1080

clean:
	rm -rf $(VENV) demo_out .pytest_cache
