# `make demo` and `make test` work on a fresh clone: they create the virtual
# environment when it is missing and install the package into it first.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install demo test test-fast lint format bench docs dist soak clean

# The demo installs only what its figure runs (dartil and its core dependencies); the
# development set (Ray, W&B, TensorBoard, SB3, MuJoCo, the docs tools: about 2 GB) is
# for `make test`.
DEMO_STAMP := $(VENV)/.installed-demo

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(DEMO_STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e .
	touch $(DEMO_STAMP)

$(STAMP): pyproject.toml | $(BIN)/python
	# The local CPU build of PyTorch where this machine has it (seconds, not gigabytes).
	$(BIN)/python -m pip install --quiet torch==2.13.0 || echo "no local torch 2.13.0; pip will resolve torch>=2.2"
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP) $(DEMO_STAMP)

install: $(STAMP)

demo: $(DEMO_STAMP)
	$(BIN)/dartil reproduce fig1 --scale quick --jobs 2 --out runs --resume

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks
	$(BIN)/lint-imports

# The whole suite, slow tests included, in two processes (pytest-xdist); the tests that
# start Ray share one of them, in turn (tests/conftest.py), so two Rays never meet.
test: lint
	$(BIN)/python -m pytest -m "(slow or not slow) and not soak" -q -n 2 --dist loadgroup

# The soak: 1,000 short runs on each backend in one process (minutes; not in make test).
soak: $(STAMP)
	$(BIN)/python -m pytest -m soak -q -s tests/test_soak.py

# The default, fast selection (slow tests excluded).
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q

format: $(STAMP)
	$(BIN)/ruff format src tests benchmarks
	$(BIN)/ruff check --fix src tests benchmarks

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_core.py

# The documentation site (mkdocs-material, the API from the docstrings, the CLI reference
# from the parser), built strictly (a warning fails it) into build/site: the docs extra
# only (no PyTorch, Ray or MuJoCo), where `make install` has not put everything there.
DOCS_STAMP := $(VENV)/.installed-docs

$(DOCS_STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[docs]'
	touch $(DOCS_STAMP)

docs: $(DOCS_STAMP)
	$(BIN)/mkdocs build --strict --site-dir build/site

# The sdist and the wheel, checked by twine, in dist/.
dist: $(STAMP)
	rm -rf dist
	$(BIN)/python -m build --outdir dist
	$(BIN)/twine check dist/*

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
