# The two commands of the README: `make reproduce` and `make test`. Both set up .venv themselves.
PY      := .venv/bin/python
STAMP   := .venv/.installed
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl
export HF_HUB_OFFLINE := 1
export TRANSFORMERS_OFFLINE := 1

.PHONY: setup test reproduce lab bench viewer lint sync clean

setup: $(STAMP)

# torch and torchvision are pinned together in requirements.txt, so one pip call installs both.
$(STAMP): requirements.txt
	@bash scripts/system_deps.sh
	@test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements.txt
	@$(PY) -c "import site, pathlib; pathlib.Path(site.getsitepackages()[0], 'dtlib-root.pth').write_text('$(CURDIR)\\n')"
	@touch $(STAMP)

test: setup
	$(PY) -m pytest -q

reproduce: setup
	$(PY) -m dtlib reproduce --preset cpu

lab: setup
	.venv/bin/jupyter lab notebooks/

bench: setup
	@for f in bench/*.py; do echo "== $$f"; $(PY) $$f || exit 1; done

viewer: setup
	$(PY) -m dtlib view --task peg_in_hole --seed 0

lint: setup
	.venv/bin/ruff check .
	.venv/bin/lint-imports

# Regenerate each notebooks/*.ipynb (without outputs) from its jupytext py:percent pair.
sync: setup
	$(PY) -m dtlib sync-notebooks

clean:
	rm -rf build .pytest_cache
