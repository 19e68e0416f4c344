# nlospipe: two commands on a fresh machine.
#   make test   set up .venv, then run the test suite
#   make demo   set up .venv, then simulate -> reconstruct -> render on the simulated rig
#   make bench  set up .venv, then run the paper and validation benchmarks (docs/benchmarks.md)
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
RUN    ?= run

.PHONY: setup test demo bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest

demo: $(STAMP)
	bash scripts/demo.sh $(BIN)/nlospipe $(RUN)

# the measured workloads of docs/benchmarks.md (tens of minutes; the validation one needs ../shared)
bench: $(STAMP)
	$(BIN)/nlospipe bench paper -o $(RUN)/bench
	$(BIN)/nlospipe bench validation -o $(RUN)/bench

clean:
	rm -rf $(VENV) run .pytest_cache
