# Two commands on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test check lint bench results measure clean mosquitto browser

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

# `make demo` needs only the tools' extra; `make test` adds the test extras on top.
DEMO_STAMP := $(VENV)/.installed-demo
$(DEMO_STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[tools]'
	touch $(DEMO_STAMP)

$(STAMP): pyproject.toml $(DEMO_STAMP)
	$(PY) -m pip install --quiet -e '.[test]'
	@# Installed, the tools are `companion_tools`; the tests import them from the checkout
	@# as `tools`, so the checkout's root goes on this venv's path.
	$(PY) -c "import pathlib, sysconfig; pathlib.Path(sysconfig.get_paths()['purelib'], 'companion-checkout.pth').write_text('$(CURDIR)\n')"
	touch $(STAMP)

# The paper's scenario offline, then a real-scale crossing flown in lockstep over MAVLink
# and its HTML report (out/demo/crossing/report/report.html).
demo: $(DEMO_STAMP)
	$(VENV)/bin/companion demo --out out/demo
	$(VENV)/bin/companion sitl --lockstep --scenario configs/scenarios/crossing.toml \
	  --config configs/companion.toml --out out/demo/crossing
	$(VENV)/bin/companion analyze out/demo/crossing/companion.mcap \
	  --truth out/demo/crossing/truth.csv --scenario configs/scenarios/crossing.toml \
	  --out out/demo/crossing/report

lint: $(STAMP)
	$(PY) -m ruff check companion sim_bridge tools tests
	$(PY) -m ruff format --check companion sim_bridge tools tests
	$(PY) -m mypy
	$(VENV)/bin/lint-imports --no-cache

# While developing: lint, types, the layer contract and the tests not marked slow.
check: $(STAMP) mosquitto lint
	$(PY) -m pytest -q -m "not slow" -n 2

# Two workers, one per core of this machine, the slow tests first (tests/conftest.py): the
# suite in about 15 min instead of 26. Real-time tests then run beside another test.
test: $(STAMP) mosquitto browser lint
	$(PY) -m pytest -n 2 --dist worksteal

bench: $(STAMP)
	$(VENV)/bin/companion bench tick

# docs/results.md from the JSON in docs/results/ (each names the command that wrote it).
results: $(DEMO_STAMP)
	$(VENV)/bin/companion results $(sort $(wildcard docs/results/*.json)) --out docs/results.md

# Measure the quick figures again into docs/results/, then the page. The long campaigns
# (envelope: 1000 encounters) are run by hand with --out, their campaign.json copied in.
measure: $(DEMO_STAMP)
	$(VENV)/bin/companion bench tick --json > docs/results/tick.json
	$(VENV)/bin/companion bench lockstep --json --top 0 > docs/results/lockstep.json
	$(VENV)/bin/companion bench estimation --json > docs/results/estimation.json
	$(VENV)/bin/companion bench structured --json > docs/results/structured.json
	$(VENV)/bin/companion bench loop --json --config configs/companion.toml > docs/results/loop.json
	$(VENV)/bin/companion bench codec --json > docs/results/codec.json
	$(VENV)/bin/companion campaign --spec configs/campaigns/background.toml --out out/background --quiet
	cp out/background/campaign.json docs/results/background.json
	$(MAKE) results

clean:
	rm -rf $(VENV) out .pytest_cache .mypy_cache .ruff_cache
