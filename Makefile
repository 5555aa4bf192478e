# Everything a fresh machine needs: the Debian package open3d's wheel links against, a virtual
# environment, the project and its test tools. `make run` / `make test` call this first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: setup browser run demo test bench clean

$(BIN)/.installed: pyproject.toml
	@if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then \
	  (apt-get update -qq && apt-get install -y -qq libusb-1.0-0) >/dev/null \
	  || { echo "could not install libusb-1.0-0 (open3d needs it): run as root or install it"; exit 1; }; \
	fi
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	touch $@

# numba compiles the kernels on first use and caches them on disk: compile them once here, not
# inside the first run (or in every parallel worker of it). A few seconds once they are cached.
setup: $(BIN)/.installed
	$(BIN)/python -m tofeval.warmup

# Debian's Chromium, for the test that opens report.html in a real headless browser.
browser:
	sh scripts/install-chromium.sh

run: setup
	$(BIN)/tofeval run experiments/paper_fig11.toml --out results

demo: setup
	$(BIN)/tofeval demo --out results

test: setup browser
	$(BIN)/python -m pytest -q

bench: setup
	$(BIN)/python -m benchmarks

clean:
	rm -rf $(VENV) results
