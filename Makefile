# Set-up and checks. Every install step lives here; `make test` is what CI runs.
PY      ?= python3
VENV    ?= .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
# torch first, pinned: 2.13.0 is the CPU build on this disk; an unpinned torch pulls GBs of CUDA.
TORCH   := torch==2.13.0

.PHONY: venv browser serve demo test test-slow bench clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet $(TORCH)
	$(BIN)/pip install --quiet -e ".[test,bench]"
	touch $(STAMP)

venv: $(STAMP)

## main job: the service with its embedded defaults (SQLite in ./data, one worker, quick HC-1D pool)
serve: $(STAMP)
	$(BIN)/curripo serve

## the core's quick demo: build the quick pool, fit a bank of 12 scripted users, print both
demo: $(STAMP)
	$(BIN)/curripo demo --task hc-1d --users 12

## Debian's Chromium for the browser tests (tests/app/test_pages.py drives it with Playwright); needs
## root for apt. If it cannot be installed, those tests skip and say why; nothing else depends on it.
browser:
	@command -v chromium >/dev/null 2>&1 || { echo "installing Debian's chromium for the browser tests ..."; \
	  export DEBIAN_FRONTEND=noninteractive; \
	  apt-get install -y -q chromium >/dev/null 2>&1 || { apt-get update -q >/dev/null 2>&1 && \
	  apt-get install -y -q chromium >/dev/null 2>&1; } || echo "chromium could not be installed: browser tests will skip"; }

## the test suite (CI): under 10 minutes on 2 cores
test: $(STAMP) browser
	$(BIN)/python -m pytest -q

## long checks kept out of CI (minutes each)
test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow

bench: $(STAMP)
	$(BIN)/curripo bench ppo --task hc-1d --json

clean:
	rm -rf $(VENV) .pytest_cache
