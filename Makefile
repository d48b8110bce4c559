# The two set-up commands of the README: `make demo` and `make test`.
# Both create .venv on first use (Python 3.11, pip and make are all they need).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test lint bench clean readme-figures

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# CPU build of torch from the local wheel first; a plain `torch` would pull a CUDA build.
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q --only-binary=:all: -e '.[dev]'
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/bivo demo

# The README's "What you get" section and docs/demo-results.md, from a demo run (finished
# stages are reused; DEMO_OUT=/some/run points at another run's folder).
DEMO_OUT ?= runs/demo
readme-figures: $(STAMP)
	$(BIN)/bivo demo --out $(DEMO_OUT)
	$(BIN)/python scripts/update_readme.py --demo $(DEMO_OUT)

# The test files run on one pytest-xdist worker per core (a file's tests stay together, so its
# module fixtures are built once); `$(BIN)/python -m pytest` alone runs them in one process.
test: $(STAMP)
	$(BIN)/python -m pytest -q -n auto --dist loadfile

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) build *.egg-info
