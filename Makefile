# lattice-session developer entry points. Everything runs from .venv/bin; nothing is activated.
#   make test    venv + editable install (.[test]) + web client build + lint + pytest (what CI runs)
#   make test-fast   pytest without the tests marked slow (the edit-test loop; no lint, no web build)
#   make demo    start the session server with the demo scenes and print their links
#   make assets  rebuild the demo scenes' assets from ../shared/data (assets-check compares)
#   make lint    ruff check + ruff format --check + mypy (the packages in pyproject's [tool.mypy])
#   make format  ruff format + ruff check --fix
#   make bench   run every bench/*.py script

VENV      ?= .venv
PY        := $(VENV)/bin/python
WEB       := clients/web
PYTEST_ARGS ?=
# Offscreen VTK without a display (EGL, Mesa llvmpipe); see docs in README.
export VTK_DEFAULT_OPENGL_WINDOW ?= vtkEGLRenderWindow

# uv on PATH, else the one installed into the venv (after the pip fallback below).
UV = $(shell command -v uv 2>/dev/null || echo $(VENV)/bin/uv)

.PHONY: test test-fast demo assets assets-check lint format bench venv install web lock

# The tests that only compute run on every core first; the rest, which time latencies and
# failovers, then run alone (tests/conftest.py COMPUTE_FILES).
test: install web lint
	$(PY) -m pytest -m compute -n auto $(PYTEST_ARGS)
	$(PY) -m pytest -m "not compute" $(PYTEST_ARGS)

test-fast: install
	$(PY) -m pytest -m "not slow" $(PYTEST_ARGS)

# The main job on its embedded defaults: the session server with every demo scene, one
# session each (docs/scenes.md), on 127.0.0.1:8765 (data in ./lattice-data); it prints a
# presenter and a viewer link per scene.
demo: install web
	$(VENV)/bin/lattice demo --scene all

# Rebuild the demo scenes' assets (scenes/assets/) from ../shared/data; assets-check compares.
assets: install
	$(PY) -m scenes.build_assets

assets-check: install
	$(PY) -m scenes.build_assets --check

lint: install
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

format: install
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

bench: install
	@set -e; for script in bench/*.py; do \
	    [ -e "$$script" ] || { echo "no bench/*.py scripts"; break; }; \
	    echo "== $$script"; $(PY) "$$script"; \
	done

venv: $(PY)

# A venv from uv when available (fast), else python3 -m venv, which then gets uv via pip.
$(PY):
	@if command -v uv >/dev/null 2>&1; then \
	    uv venv --python python3 $(VENV); \
	else \
	    python3 -m venv $(VENV) && $(VENV)/bin/pip install -q --disable-pip-version-check uv; \
	fi

install: $(VENV)/.installed

# Re-installs only when the project metadata or the locked versions change.
$(VENV)/.installed: pyproject.toml requirements.lock | $(PY)
	$(UV) pip install --python $(PY) -c requirements.lock -e '.[test]'
	@touch $@

# Re-resolve the newest versions pyproject.toml allows and lock them (then run make test).
lock: | $(PY)
	$(UV) pip install --python $(PY) --upgrade -e '.[test]'
	@{ sed -n '1,2p' requirements.lock; \
	   $(UV) pip freeze --python $(PY) --exclude-editable | grep -v -E '^(pip|setuptools|uv)=='; \
	 } > requirements.lock.new && mv requirements.lock.new requirements.lock
	@touch $(VENV)/.installed

# The web client is optional: built only when clients/web/package.json exists.
web:
	@if [ -f $(WEB)/package.json ]; then \
	    cd $(WEB) && npm ci --no-audit --no-fund && npm run --if-present build; \
	else \
	    echo "no $(WEB)/package.json: skipping the web client build"; \
	fi
