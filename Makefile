# One-command set-up: `make demo` runs the main job, `make test` the test suite.
# The virtual environment is reinstalled only when pyproject.toml (or the checkout's path, which
# the editable install points to) changes.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-$(shell (cat pyproject.toml; pwd) | cksum | cut -d' ' -f1)

.PHONY: setup demo test lint bench clean

setup: $(STAMP)

# Mesa's software OpenGL, for headless MuJoCo rendering (the robot extra): installed when missing (CI runs as root).
RENDER_DEBS := libegl1 libegl-mesa0 libgl1-mesa-dri

$(STAMP): pyproject.toml
	dpkg -s $(RENDER_DEBS) >/dev/null 2>&1 || (apt-get update && apt-get install -y --no-install-recommends $(RENDER_DEBS))
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev,train]'
	rm -f $(VENV)/.installed-*
	touch $(STAMP)

demo: setup
	$(BIN)/python examples/demo.py --out out/demo

test: setup
	$(BIN)/python -m pytest -q

lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

bench: setup
	$(BIN)/python benchmarks/run_all.py

clean:
	rm -rf out build *.egg-info
