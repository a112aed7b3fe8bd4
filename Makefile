# Every target does its own set-up on a fresh machine: a .venv with torch 2.13.0 (CPU wheel on
# this disk; any other torch request pulls a multi-GB CUDA build) installed first, then this
# package in editable mode with its dev extra.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
PRESET ?= quick
OUT ?= results

# The thesis's experiments, chapter 4 then chapter 6; two_step (6.4) is the main result.
RECIPES := identification mountain_car cable_tracking_sim cartpole policy_gradients two_step vision mission
# The order `make demo` starts them in: longest first (full presets' wall times), so JOBS lanes end together.
DEMO_ORDER := mountain_car two_step cable_tracking_sim policy_gradients cartpole vision identification mission
# Recipes run side by side (each steps on one torch thread); JOBS=1 runs them one after another.
JOBS ?= 2
# The recipes whose independent learners can step in processes of their own (--jobs, training/parallel.py): with
# JOBS lanes filling the cores each steps them one after another (--jobs 1); with JOBS=1 they use the cores (0).
PARALLEL_RECIPES := mountain_car cable_tracking_sim cartpole two_step
RECIPE_JOBS ?= $(if $(filter 1,$(JOBS)),0,1)

.PHONY: setup lint test demo $(addprefix demo-,$(RECIPES)) bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

setup: $(STAMP)

# ruff, configured in pyproject.toml: the linter, then the formatter in check mode (nothing is rewritten).
lint: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

test: $(STAMP)
	$(PY) -m pytest -n 2 -q

# PRESET=quick (default): every recipe's under-a-minute preset; PRESET=full: the thesis's scale. Each recipe's
# output goes to $(OUT)/<recipe>.log (progress bars show on a terminal only); a failure prints its log's tail
# and stops the demo.
demo: $(STAMP)
	@mkdir -p $(OUT)
	@$(MAKE) --no-print-directory -j$(JOBS) $(addprefix demo-,$(DEMO_ORDER))

$(addprefix demo-,$(RECIPES)): demo-%: $(STAMP)
	@echo "== recipes/$*.py ($(PRESET)) -> $(OUT)/$* (log $(OUT)/$*.log)"
	@start=$$(date +%s); \
	if $(PY) recipes/$*.py $(if $(filter quick,$(PRESET)),--quick,) $(if $(filter $*,$(PARALLEL_RECIPES)),--jobs \
	$(RECIPE_JOBS),) --out $(OUT)/$* > $(OUT)/$*.log 2>&1; \
	then echo "   recipes/$*.py done in $$(( $$(date +%s) - start )) s"; \
	else echo "!! recipes/$*.py failed (log $(OUT)/$*.log):"; tail -n 20 $(OUT)/$*.log; exit 1; fi

# Printed tables + JSON in benchmarks/results/ (one thread: compare ratios within one run).
bench: $(STAMP)
	for b in throughput auv_model cable_tracking vision export; do OMP_NUM_THREADS=1 $(PY) benchmarks/$$b.py --out benchmarks/results || exit 1; done
	OMP_NUM_THREADS=1 $(PY) benchmarks/training.py
	OMP_NUM_THREADS=1 $(PY) benchmarks/family.py
	OMP_NUM_THREADS=1 $(PY) benchmarks/scaling.py
	@# the whole 6.3 experiment (~20 min); MushroomRL's side needs `pip install -e ".[peers]"`, else ours only
	OMP_NUM_THREADS=1 $(PY) benchmarks/peers.py

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache
