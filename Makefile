# Two commands on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(VENV)/bin/pip
STAMP  := $(VENV)/.installed

.PHONY: install demo browser lint test test-fast bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	# torch first, pinned: an unpinned torch pulls a multi-GB CUDA build on a CPU machine.
	$(PIP) install -q torch==2.13.0
	$(PIP) install -q -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	MUJOCO_GL=egl $(VENV)/bin/clarify demo

# The labelling page's end-to-end test drives Debian's Chromium (no browser download).
browser:
	@test -x /usr/bin/chromium || { I='apt-get update -qq && apt-get install -y -qq --no-install-recommends chromium'; \
	  if [ "$$(id -u)" = 0 ]; then sh -c "$$I"; else sudo sh -c "$$I"; fi; }

lint: $(STAMP)
	$(VENV)/bin/ruff check src tests benchmarks
	$(VENV)/bin/mypy

# Two pytest workers, one per core (each test process runs one torch thread).
test: lint browser
	MUJOCO_GL=egl $(PY) -m pytest -q -n 2

test-fast: $(STAMP)
	MUJOCO_GL=egl $(PY) -m pytest -q -m "not slow"

bench: $(STAMP)
	$(PY) benchmarks/iql_throughput.py
	$(PY) benchmarks/encoder_throughput.py

clean:
	rm -rf $(VENV) build src/*.egg-info .pytest_cache
