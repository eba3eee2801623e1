# Two commands on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test check lint bench clean mosquitto browser

# The MQTT tests need a real broker: Debian's mosquitto, installed when missing.
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
mosquitto:
	@command -v mosquitto >/dev/null || [ -x /usr/sbin/mosquitto ] || \
	  ( $(SUDO) apt-get update -qq && \
	    DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq mosquitto >/dev/null )

# The report tests open the HTML in a real headless browser: Debian's chromium and its driver.
browser:
	@command -v chromedriver >/dev/null || \
	  ( $(SUDO) apt-get update -qq && \
	    DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq chromium chromium-driver >/dev/null )

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	@# `tools` is not in the wheel (a vehicle installs the product and the simulator only);
	@# the checkout's root on this venv's path makes it importable, so `companion campaign` etc.
	$(PY) -c "import pathlib, sysconfig; pathlib.Path(sysconfig.get_paths()['purelib'], 'companion-checkout.pth').write_text('$(CURDIR)\n')"
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/companion demo --out out/demo

lint: $(STAMP)
	$(PY) -m ruff check companion sim_bridge tools tests
	$(PY) -m ruff format --check companion sim_bridge tools tests
	$(PY) -m mypy
	$(VENV)/bin/lint-imports --no-cache

# While developing: lint, types, the layer contract and the tests not marked slow (< 2 min).
check: $(STAMP) mosquitto lint
	$(PY) -m pytest -q -m "not slow"

test: $(STAMP) mosquitto browser lint
	$(PY) -m pytest

bench: $(STAMP)
	$(VENV)/bin/companion bench tick

clean:
	rm -rf $(VENV) out .pytest_cache .mypy_cache .ruff_cache
