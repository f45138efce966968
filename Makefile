# One command sets up and runs the demo, one runs the tests. Both install what they need on a
# fresh Debian 12 machine (system packages, a virtualenv with pinned wheels) and are quick when
# already set up.
SHELL := /bin/bash
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
SYSTEM_PACKAGES := libllvm19 libusb-1.0-0 chromium
CORES ?= 2

.PHONY: setup system demo test lint check clean-results

setup: system $(STAMP)

# Debian packages: LLVM 19 for Mitsuba's llvm variant (Debian 12's LLVM 15 aborts), libusb for
# open3d, chromium for the report's headless-browser test (tests/test_report.py). Installed only
# when missing; needs root (or sudo).
system:
	@missing=""; for p in $(SYSTEM_PACKAGES); do \
	  dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q "install ok installed" || missing="$$missing $$p"; \
	done; \
	if [ -n "$$missing" ]; then \
	  echo "installing system packages:$$missing"; \
	  SUDO=""; [ "$$(id -u)" -ne 0 ] && SUDO="sudo"; \
	  $$SUDO apt-get update -qq && $$SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing; \
	fi

$(STAMP): requirements.lock pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip==26.3
	$(BIN)/pip install -q -r requirements.lock
	$(BIN)/pip install -q --no-deps -e .
	touch $(STAMP)

# The demo: a synthetic scene rendered by Mitsuba, run through every stage.
demo: setup
	$(BIN)/snakemake --cores $(CORES) --config scene=demo

lint: setup
	$(BIN)/ruff check relight tests workflow bench
	$(BIN)/ruff format --check relight tests workflow bench
	$(BIN)/mypy
	@# Snakemake's linter, less its advice to give each rule a conda env or container: the
	@# workflow runs in the pinned virtualenv that `make setup` builds.
	@$(BIN)/snakemake --lint --config scene=demo > .snakemake-lint.txt 2>&1 || true; \
	if grep -E '^\s+\* ' .snakemake-lint.txt | grep -v 'Specify a conda environment or container'; then \
	  cat .snakemake-lint.txt; rm -f .snakemake-lint.txt; exit 1; fi; rm -f .snakemake-lint.txt; \
	echo "snakemake --lint: clean (conda/container advice aside)"

test: setup lint
	$(BIN)/pytest -n 2 --dist loadgroup -q

clean-results:
	rm -rf results .snakemake
