# The two quickstart commands: `make demo` and `make test`. Both set everything up first.
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
PLUGINS := $(wildcard plugins/*/pyproject.toml)
# pytest-xdist workers for `make test` (each test file runs whole in one worker); 0 runs the suite serially.
TEST_WORKERS ?= 2

# Debian packages some tests drive: headless Chromium (the HTML report; with chromedriver, the
# console) and systemd-analyze (the unit file). Installed when missing and we are root with apt;
# elsewhere those tests say why.
SYSTEM_PACKAGES := chromium:chromium chromedriver:chromium-driver systemd-analyze:systemd

.PHONY: setup system-deps demo test lint clean bench

$(BIN)/activate:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip setuptools wheel

# Editable installs: only a changed pyproject.toml (dependencies, entry points) needs pip again, so a
# second `make setup` / `make demo` / `make test` starts in a second. `make clean` (or touch a
# pyproject.toml) forces it.
STAMP := $(VENV)/.setup-stamp

setup: $(STAMP)

$(STAMP): $(BIN)/activate pyproject.toml protocols/pyproject.toml $(PLUGINS)
	$(BIN)/pip install -q -e ".[dev,console]" -e ./protocols $(foreach p,$(PLUGINS),-e "./$(dir $(p))[test]")
	touch $@

demo: setup
	$(BIN)/calsvc demo

system-deps:
	@missing=""; for pair in $(SYSTEM_PACKAGES); do \
	  command -v $${pair%%:*} >/dev/null 2>&1 || missing="$$missing $${pair#*:}"; done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing; \
	  else echo "note: install$$missing for the report and systemd tests"; fi; fi

test: setup system-deps
	$(BIN)/ruff check .
	$(BIN)/mypy calsvc/core
	$(BIN)/pytest -n $(TEST_WORKERS) --dist loadfile

bench: setup
	$(BIN)/pip install -q -e ".[bench]"
	$(BIN)/python benchmarks/identify.py

clean:
	rm -rf $(VENV) build *.egg-info
