# Two commands: `make demo` (the main job) and `make test`. Both set up .venv first.
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-dev
export MUJOCO_GL ?= egl
DEMO_OUT ?= demo_out

.PHONY: demo test setup bench clean

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $@

setup: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/wpe demo --out $(DEMO_OUT)

test: $(STAMP)
	$(VENV)/bin/pytest -q

bench: $(STAMP)
	$(PY) benchmarks/collect.py

clean:
	rm -rf $(VENV) $(DEMO_OUT)
