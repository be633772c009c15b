# Two entry points for a new user (see README): `make demo` and `make test`.
# Both create .venv and install everything on a fresh clone; later runs reuse it.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test test-all bench reproduce clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	@# the browser test of `report html` drives Debian's chromium (Playwright never downloads a browser):
	@# installed here when missing and we are root; otherwise that test skips and says why
	@command -v chromium >/dev/null || [ "$$(id -u)" != 0 ] || \
	  (apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium) || \
	  echo "chromium not installed: the browser test of report html will skip"
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/ddbench eval matrix quick --out runs/quick --resume   # --resume: a rerun reuses the stored cells
	$(BIN)/ddbench report html runs/quick -o runs/quick/report.html
	@echo "report: $(CURDIR)/runs/quick/report.html"

test: $(STAMP)
	$(BIN)/python -m pytest -n 2 -m "not slow" tests   # 2 workers (pytest-xdist): the 2 cores CI has
	bash .ci/wheel-smoke.sh --trials 1 --train-seeds 1   # the wheel, installed into a throwaway venv, run outside the checkout

test-all: $(STAMP)
	$(BIN)/python -m pytest tests

bench: $(STAMP)
	$(BIN)/ddbench bench all

reproduce: $(STAMP)
	$(BIN)/ddbench reproduce --budget paper --out results

clean:
	rm -rf runs .pytest_cache
