# stage-sim: the two commands a newcomer needs are `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test bench clean system-deps demo-deps

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)

# System packages from Debian: Graphviz (the Diagram picture of the report), CalculiX (checks the
# exported .inp), Chromium (renders the Meshcat page) and a C compiler (the exported controller).
APT = $(if $(filter 0,$(shell id -u)),,sudo) apt-get

demo-deps:
	@command -v dot >/dev/null || { $(APT) update -qq && $(APT) install -y -qq graphviz >/dev/null; }

system-deps: demo-deps
	@command -v ccx >/dev/null && command -v chromium >/dev/null && command -v gcc >/dev/null || { \
	  $(APT) update -qq && $(APT) install -y -qq calculix-ccx chromium gcc >/dev/null; }

demo: setup demo-deps
	$(BIN)/stage-sim report --out out

test: setup system-deps
	$(BIN)/python -m pytest -q

bench: setup
	$(BIN)/python tools/bench.py

clean:
	rm -rf $(VENV) .cache out
