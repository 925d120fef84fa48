# Two commands on a fresh clone: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test
OUT := out

LINT_PATHS := oio_slam tests benchmarks scripts examples

.PHONY: demo test lint bench setup clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

$(STAMP): $(PY) pyproject.toml
	$(PY) -m pip install --quiet -e .
	touch $@

$(TEST_STAMP): $(PY) pyproject.toml
	$(PY) -m pip install --quiet -e '.[test]'
	touch $@ $(STAMP)

setup: $(STAMP)

# one full trial on the simulator: iSAM2 seeker, MOX, the paper's protocol on the SO-101
demo: $(STAMP)
	mkdir -p $(OUT)
	$(VENV)/bin/oio-slam run --algo isam2 --sensor mox --seed 0 \
		--json $(OUT)/demo.json --log $(OUT)/demo.mcap --rrd $(OUT)/demo.rrd
	@echo "wrote $(OUT)/demo.json $(OUT)/demo.mcap $(OUT)/demo.rrd (open with: rerun $(OUT)/demo.rrd)"

# style and types first (fail fast), then the suite
lint: $(TEST_STAMP)
	$(VENV)/bin/ruff check $(LINT_PATHS)
	$(VENV)/bin/ruff format --check $(LINT_PATHS)
	$(VENV)/bin/mypy oio_slam

test: lint
	$(PY) -m pytest -q; rc=$$?; if [ $$rc -eq 5 ]; then echo "no tests collected"; exit 0; fi; exit $$rc

# speed benchmarks (figures under out/bench/); the experiment grid is `oio-slam bench`
bench: $(STAMP)
	mkdir -p $(OUT)/bench
	for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) $(OUT) *.egg-info .mypy_cache .ruff_cache
