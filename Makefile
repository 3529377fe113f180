PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip

.PHONY: demo test bench bench-quick lint clean

$(VENV)/bin/activate:
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --upgrade pip >/dev/null

$(VENV)/.installed: pyproject.toml | $(VENV)/bin/activate
	$(PIP) install -e .
	touch $@

$(VENV)/.installed-test: pyproject.toml | $(VENV)/bin/activate
	$(PIP) install -e ".[test]"
	touch $@ $(VENV)/.installed

demo: $(VENV)/.installed
	$(VENV)/bin/jaxcoh demo --out out

test: $(VENV)/.installed-test
	$(PY) -m pytest -q -n 2 --dist loadfile

$(VENV)/.installed-bench: pyproject.toml | $(VENV)/bin/activate
	$(PIP) install -e ".[test,bench]"
	touch $@ $(VENV)/.installed-test $(VENV)/.installed

bench: $(VENV)/.installed-bench
	$(PY) benchmarks/run_all.py

bench-quick: $(VENV)/.installed-bench
	$(PY) benchmarks/run_all.py --quick

lint: $(VENV)/.installed-test
	$(VENV)/bin/ruff check jaxcoh tests benchmarks calibration

clean:
	rm -rf $(VENV) out .pytest_cache
