# One entry point for a fresh clone: `make all` sets up and runs the main job, `make test` runs the tests.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
WORK ?= work
# torch: the CPU build by default. PyPI's Linux torch wheel is the multi-GB CUDA build, so the CPU
# one comes from PyTorch's CPU wheel index, pinned with its local label (torch==2.13.0+cpu). The
# index is passed only when a dry run shows pip cannot already resolve that exact build (a local
# wheel or a mirror), so a machine that cannot reach the index is not slowed by its retries (pip
# retries an unreachable index 5 times per package). A CUDA build for GPU training:
#   make setup TORCH_VARIANT=cu128        (any variant PyTorch publishes for TORCH_VERSION)
# PyPI's own default build: make setup TORCH_VARIANT= TORCH_INDEX=
TORCH_VERSION ?= 2.13.0
TORCH_VARIANT ?= cpu
TORCH_INDEX ?= https://download.pytorch.org/whl/$(TORCH_VARIANT)
TORCH_REQ := torch==$(TORCH_VERSION)$(if $(TORCH_VARIANT),+$(TORCH_VARIANT))

.PHONY: setup all test test-slow soak bench vgg-widths edge edge-table clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip
	@if [ -z "$(TORCH_INDEX)" ] || $(BIN)/pip install --dry-run --no-deps --quiet "$(TORCH_REQ)" >/dev/null 2>&1; then \
	  echo "installing $(TORCH_REQ) from pip's configured sources"; \
	  $(BIN)/pip install "$(TORCH_REQ)"; \
	else \
	  echo "installing $(TORCH_REQ) from $(or $(TORCH_INDEX),PyPI) (not resolvable from pip's configured sources)"; \
	  $(BIN)/pip install $(if $(TORCH_INDEX),--extra-index-url $(TORCH_INDEX)) "$(TORCH_REQ)"; \
	fi

# The editable install builds the tick's compiled loops into runtime/plop_runtime/ once, so a changed C
# source or build script must reinstall too (else the tests run the previous binary). The old binary
# goes first: the extension is optional, and a build that fails must leave none rather than a stale one.
$(VENV)/.installed: $(BIN)/python pyproject.toml runtime/pyproject.toml runtime/setup.py runtime/plop_runtime/_tick.c \
		runtime/plop_runtime/tools/_clock.c
	rm -f runtime/plop_runtime/_tick.*.so runtime/plop_runtime/tools/_clock.*.so
	$(BIN)/pip install -e ./runtime -e '.[dev]'
	touch $@

setup: $(VENV)/.installed

all: setup
	BIN=$(BIN) scripts/main_job.sh $(WORK)

test: setup
	$(BIN)/python -m pytest -q

test-slow: setup
	$(BIN)/python -m pytest -q -m slow

# The long soak (20,000 streaming steps on the small no-seg INT8 bundle of `make all`).
soak: setup
	$(BIN)/plop-soak $(WORK)/bundles/small-noseg-int8 --data $(WORK)/data --steps 20000 --json $(WORK)/soak.json

# The paper-preset benchmark matrix (after `make all`): this machine's reports in benchmarks/machines/<kind>/,
# then benchmarks/RESULTS.md (one section per machine kind measured).
# The PT2E INT8 torch peer needs torchao (PT2E moved there from torch.ao); a benchmark-only package,
# so it is installed here, not declared by the project.
TORCHAO_REQ ?= torchao==0.18.0
bench: setup
	$(BIN)/python -c 'import torchao' 2>/dev/null || $(BIN)/pip install "$(TORCHAO_REQ)"
	BIN=$(BIN) benchmarks/run_paper.sh $(WORK)

# The VGG16 family at the widths plop-compress gives at ratio 0 / 0.25 / 0.5 / 0.75, BEV encoder narrowed too, random
# weights, INT8, on 2 pinned cores (after `make all`; speed only): this machine's vgg_widths.json and RESULTS.md.
vgg-widths: setup
	BIN=$(BIN) scripts/paper_data.sh $(WORK) paper
	$(BIN)/python -m benchmarks.vgg_widths --data $(WORK)/paper/data --work $(WORK)/vgg-widths
	$(BIN)/python -m benchmarks.write_results

# The edge preset (issue 11) at 224 x 400 on 2 cores, 21 minutes on 2 AMX cores (18 of them training) (after `make all`):
# WORK/edge/edge.pt and its test-split report beside constant velocity.
edge: setup
	BIN=$(BIN) scripts/edge.sh $(WORK)

# The issue-11 table (after `make edge`): prune at 25/50/75 % (distilled and plain), score on the test
# split, export INT8 bundles, plop-bench natively and with oneDNN capped to AVX-512 VNNI / AVX2
# (a CPU without AMX; kernel-level estimates): this machine's benchmarks/machines/<kind>/edge/, then benchmarks/EDGE.md. About 45 minutes on 2 cores (44 measured, with the seed repeats).
edge-table: setup
	BIN=$(BIN) benchmarks/run_edge.sh $(WORK)

clean:
	rm -rf $(VENV) $(WORK)
