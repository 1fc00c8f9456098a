# mrslam: the README's two commands are `make demo` and `make test`.
# Each installs everything first: Debian system packages (needs root or sudo),
# a virtual environment in .venv, and the project into it (with the dev and viz extras).

PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
# libusb-1.0-0: open3d's import; libegl1 + libgl1-mesa-dri: offscreen OpenGL (EGL, llvmpipe)
# for the synthetic-world renderer; iproute2: network-namespace failure tests; chromium: the test that
# renders report.html in a real browser (optional for users: report.html opens in any browser).
SYSTEM_PACKAGES := python3-venv libusb-1.0-0 libegl1 libgl1-mesa-dri libgomp1 iproute2 chromium

.PHONY: install system demo test lint clean

$(VENV)/.system-stamp:
	@if command -v apt-get >/dev/null 2>&1; then \
	  $(SUDO) apt-get update -qq && \
	  DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq --no-install-recommends $(SYSTEM_PACKAGES); \
	else echo "warning: no apt-get; install $(SYSTEM_PACKAGES) with your package manager"; fi
	@mkdir -p $(VENV) && touch $@

system: $(VENV)/.system-stamp

$(VENV)/.install-stamp: $(VENV)/.system-stamp pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev,viz]'
	@touch $@

install: $(VENV)/.install-stamp

demo: install
	$(BIN)/mrslam demo

# pytest exits 5 when it collects no test: a broken collection must not pass, so that is a failure too.
test: install
	@$(BIN)/python -m pytest -q; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test: pytest collected no tests" >&2; fi; exit $$rc

lint: install
	$(BIN)/ruff check mrslam place_recognition backend tests benchmarks

clean:
	rm -rf $(VENV) mrslam-demo .pytest_cache
