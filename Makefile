# Two commands do all set-up on a fresh machine: `make up` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
CONFIG ?= configs/quickstart.yaml
ARGS ?=
# Test processes (pytest-xdist): many tests wait on actor processes, so two share 2 cores well;
# TEST_WORKERS=0 runs the suite in one process.
TEST_WORKERS ?= 2

.PHONY: up test lint bench venv clean

# pip quiet about what is no problem: its version notice, running as root in a container, and
# setuptools' note that an editable install reads the checkout (that is the point of one).
PIP := PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_ROOT_USER_ACTION=ignore \
	PYTHONWARNINGS="ignore:Editable installation" $(BIN)/python -m pip

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	@echo "make: installing fedhub and its dependencies into $(VENV) (once; a minute or more)"
	@$(PIP) install -qq --upgrade pip  # -qq: an index notice here is not ours to show
	@# torch first and pinned: a CPU wheel of this version lies on disk here; an open range would fetch a CUDA build.
	@$(PIP) install --quiet "torch==2.13.0"
	@$(PIP) install --quiet -e ".[dev]"
	@touch $(STAMP)

venv: $(STAMP)

up: $(STAMP)
	@$(BIN)/fedhub up $(CONFIG) $(ARGS)

test: $(STAMP)
	$(BIN)/python -m pytest -n $(TEST_WORKERS) $(ARGS)

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	for b in ops/bench/*.py; do $(BIN)/python $$b --quick || exit 1; done

clean:
	rm -rf $(VENV) runs .pytest_cache
