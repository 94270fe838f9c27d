# One set-up for both README commands: `make demo` (the main job) and `make test` (the tests).
# The venv is rebuilt only when pyproject.toml changes. torch is installed first, pinned to the
# CPU wheel, so that no dependency can pull a CUDA build.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.setup-stamp
EGL_PACKAGES := libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libgles2
BROWSER_PACKAGES := chromium chromium-driver
BLENDER_PACKAGES := blender xvfb xauth

.PHONY: setup demo test base-model
setup: $(STAMP)

$(STAMP): pyproject.toml Makefile
	@# pyrender draws offscreen through EGL: Mesa's software EGL where there is no GPU.
	if ! PATH="$$PATH:/sbin:/usr/sbin" ldconfig -p | grep -q 'libEGL_mesa.so.0'; then \
	  if [ "$$(id -u)" = 0 ]; then apt-get install -y -qq $(EGL_PACKAGES) >/dev/null; \
	  else sudo apt-get install -y -qq $(EGL_PACKAGES) >/dev/null; fi; fi
	@# gloss serve's browser test drives Debian's chromium (best effort: skipped without it).
	if ! command -v chromedriver >/dev/null; then \
	  SUDO=$$([ "$$(id -u)" = 0 ] || echo sudo); \
	  $$SUDO apt-get install -y -qq $(BROWSER_PACKAGES) >/dev/null 2>&1 || \
	  { $$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq $(BROWSER_PACKAGES) >/dev/null; } || \
	  echo "chromium not installed: the gloss serve browser test will be skipped"; fi
	@# The Blender add-on's test drives Debian's Blender headless (best effort: skipped without
	@# it); xvfb lets scripts/blender_panel.py take the panel's picture.
	if ! command -v blender >/dev/null || ! command -v xvfb-run >/dev/null; then \
	  SUDO=$$([ "$$(id -u)" = 0 ] || echo sudo); \
	  $$SUDO apt-get install -y -qq --no-install-recommends $(BLENDER_PACKAGES) >/dev/null 2>&1 || \
	  echo "Blender not installed: the Blender add-on test will be skipped"; fi
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[dev,sd,ray,llm,serve]'
	@# Bytecode for the project's own modules, so that no `gloss` command compiles them (where
	@# PYTHONDONTWRITEBYTECODE is set, Python would otherwise compile them on every start).
	$(BIN)/python -m compileall -q pipeline stages
	if command -v npm >/dev/null; then \
	  npm install --silent --no-audit --no-fund --prefix .node gltf-validator@2.0.0-dev.3.10 three@0.187.0; \
	else echo "npm not found: the glTF validator test is skipped, gloss serve has no web page"; fi
	touch $(STAMP)

demo: setup
	$(BIN)/gloss run dags/smoke.yaml

test: setup
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

# Regenerate the shipped base models (stages/model/base/) from dags/pretrain.yaml: hours on a CPU.
base-model: setup
	$(BIN)/gloss run dags/pretrain.yaml
	$(BIN)/python scripts/ship_base_model.py
