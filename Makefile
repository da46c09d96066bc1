# Quick start: `make demo` then `make test` (only Python 3 and make needed).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
DEMO   := outputs/demo

.PHONY: demo test install dev browser clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

# torch first, pinned, so that pip takes the CPU wheel instead of a multi-GB CUDA build.
$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e .
	touch $@

$(VENV)/.dev: $(VENV)/.installed
	$(BIN)/pip install -q -e '.[dev]'
	touch $@

install: $(VENV)/.installed
dev: $(VENV)/.dev

demo: install
	$(BIN)/s3tracker make-data $(DEMO)/data --clips 1 --frames 48 --size 640x512 --seed 1000
	$(BIN)/s3tracker track $(DEMO)/data/synth_01000/left/seq00 --grid 10 \
		--output $(DEMO)/tracks.npz --overlay $(DEMO)/overlay.mp4
	@echo "demo outputs: $(DEMO)/tracks.npz (tracks, visible, visible_prob, queries, latency_ms) and $(DEMO)/overlay.mp4"

test: dev
	$(BIN)/python -m pytest

# The browser the page's test drives (tests/test_serve_browser.py): Debian's chromium, as root.
browser:
	@if [ -x /usr/bin/chromium ]; then echo "browser: /usr/bin/chromium is installed"; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		echo "browser: installing Debian's chromium (apt-get)"; \
		{ apt-get update -q >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >/dev/null && \
		  echo "browser: installed $$(/usr/bin/chromium --version 2>/dev/null)"; } || \
		echo "browser: apt-get could not install chromium: the browser test will be skipped"; \
	else echo "browser: no /usr/bin/chromium, and not root with apt-get: the browser test will be skipped"; fi

clean:
	rm -rf $(VENV) outputs
