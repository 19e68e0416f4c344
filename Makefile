# nlospipe: two commands on a fresh machine.
#   make test   set up .venv, then run the linters (ruff, import-linter's layer contracts) and the tests;
#               make lint: the linters alone
#   make demo   set up .venv, then simulate -> reconstruct -> render on the simulated rig
#   make bench  set up .venv, then run the paper and validation benchmarks (docs/benchmarks.md)
#   make repro  set up .venv, then reproduce the paper's section 6 (docs/reproductions.md); repro-quick: small rig
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
RUN    ?= run

.PHONY: setup test lint demo bench clean repro repro-quick

setup: $(STAMP)

# byte-compile the installed packages once: where PYTHONDONTWRITEBYTECODE is set (as on our CI
# machines) pip leaves no .pyc, and every command would compile numba's, scipy's and zarr's
# sources again at each start (reconstruct of a validation render: 5.4 -> 3.5 s wall)
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	$(BIN)/python -m compileall -q -j 0 $$($(BIN)/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
	touch $(STAMP)

test: $(STAMP)
	$(BIN)/ruff check nlospipe tests scripts
	$(BIN)/lint-imports
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check nlospipe tests scripts
	$(BIN)/lint-imports

demo: $(STAMP)
	bash scripts/demo.sh $(BIN)/nlospipe $(RUN)

# the measured workloads of docs/benchmarks.md (tens of minutes; the validation one needs ../shared)
bench: $(STAMP)
	$(BIN)/nlospipe bench paper -o $(RUN)/bench
	$(BIN)/nlospipe bench validation -o $(RUN)/bench

# The paper's section 6 on the simulated rig, one folder per experiment (docs/reproductions.md).
# Incremental: each store is a target (its zarr.json, rewritten when the store completes), so an
# interrupted run continues and a changed rig file recomputes what depends on it.
REPRO      ?= $(RUN)/repro
REPRO_RIG  ?= calib/rigs/paper.toml
REPRO_DOCS ?= docs
NLOS       := $(BIN)/nlospipe
EXPERIMENTS := letters letters_dark letters_500 mirror albedo albedo_depth
scene_letters := letters
scene_letters_dark := letters
scene_letters_500 := letters
scene_mirror := mirror
scene_albedo := albedo
scene_albedo_depth := albedo_depth
frames_letters_500 := 500
options_letters_dark := --no-ambient

repro: $(STAMP) $(foreach e,$(EXPERIMENTS),$(REPRO)/$(e)/metrics.json) $(REPRO)/validation.json
	$(BIN)/python scripts/repro_report.py $(REPRO) $(if $(REPRO_DOCS),--docs $(REPRO_DOCS))

# a few minutes: the small test rig (24 x 18 px, 10 cm voxels); its table stays in run/repro-quick
repro-quick:
	$(MAKE) repro REPRO=$(RUN)/repro-quick REPRO_RIG=calib/rigs/small.toml REPRO_DOCS= REPRO_VALIDATION=no

$(REPRO)/calib.zarr/zarr.json: $(REPRO_RIG) | $(STAMP)
	$(NLOS) simulate calibration --rig $(REPRO_RIG) --frames 500 --seed 0 -o $(REPRO)/sweep.zarr --overwrite
	$(NLOS) calibrate $(REPRO)/sweep.zarr --rig $(REPRO_RIG) -o $(REPRO)/calib.zarr --overwrite

$(REPRO)/%/capture.zarr/zarr.json: $(REPRO_RIG) | $(STAMP)
	$(NLOS) simulate capture --rig $(REPRO_RIG) --scene $(scene_$*) --frames $(or $(frames_$*),10) $(options_$*) \
	    --seed 0 -o $(REPRO)/$*/capture.zarr --overwrite

$(REPRO)/%/volume.zarr/zarr.json: $(REPRO)/%/capture.zarr/zarr.json $(REPRO)/calib.zarr/zarr.json
	$(NLOS) reconstruct $(REPRO)/$*/capture.zarr --calibration $(REPRO)/calib.zarr -o $(REPRO)/$*/volume.zarr --overwrite

$(REPRO)/%/metrics.json: $(REPRO)/%/volume.zarr/zarr.json
	$(NLOS) render $(REPRO)/$*/volume.zarr -o $(REPRO)/$*/figures --overwrite
	$(NLOS) evaluate $(REPRO)/$*/volume.zarr --truth $(REPRO)/$*/capture.zarr --json > $@.tmp
	mv $@.tmp $@

# the independent renders, where ../shared/validation lies beside the checkout
$(REPRO)/validation.json: | $(STAMP)
	@mkdir -p $(REPRO)
	if [ "$(REPRO_VALIDATION)" != no ] && [ -d ../shared/validation ]; then \
	    $(NLOS) bench validation -o $(REPRO)/bench --configs default && cp $(REPRO)/bench/validation/bench.json $@; \
	else echo '{"skipped": "no validation set (../shared/validation) or repro-quick"}' > $@; fi

.SECONDARY:

clean:
	rm -rf $(VENV) run .pytest_cache
