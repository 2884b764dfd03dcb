# suction-grasp: `make serve` and `make test` work from a fresh clone.
PYTHON ?= python3
VENV ?= .venv
PORT ?= 8000
HOST ?= 127.0.0.1
BIN := $(VENV)/bin

.PHONY: install install-dev serve test lint bench clean system-deps test-deps browser-deps

# The service imports Open3D, whose Debian wheels need libusb-1.0 at import time.
system-deps:
	@if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then :; \
	elif [ "$$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then \
		echo "Installing libusb-1.0-0 (needed by open3d) with apt-get"; \
		(apt-get install -y -qq libusb-1.0-0 >/dev/null 2>&1 || \
		 (apt-get update -qq >/dev/null 2>&1 && apt-get install -y -qq libusb-1.0-0 >/dev/null 2>&1)) || \
		{ echo "apt-get could not install libusb-1.0-0; install it yourself"; exit 1; }; \
	else \
		echo "open3d needs the system library libusb-1.0 (error: libusb-1.0.so.0: cannot open shared object file)."; \
		echo "Install it as root, e.g. 'sudo apt-get install libusb-1.0-0' (Debian/Ubuntu) or 'sudo dnf install libusb1' (Fedora)."; \
		exit 1; \
	fi

# The feedback tests run against a real PostgreSQL server they start themselves
# (initdb of a temporary cluster); without the server binaries they are skipped.
test-deps:
	@if ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1 || command -v initdb >/dev/null 2>&1; then :; \
	elif [ "$$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then \
		echo "Installing postgresql (for the feedback tests) with apt-get"; \
		(apt-get install -y -qq --no-install-recommends postgresql >/dev/null 2>&1 || \
		 (apt-get update -qq >/dev/null 2>&1 && \
		  apt-get install -y -qq --no-install-recommends postgresql >/dev/null 2>&1)) || \
		echo "apt-get could not install postgresql; the PostgreSQL tests will be skipped"; \
	else \
		echo "No PostgreSQL server binaries: the PostgreSQL tests will be skipped"; \
		echo "(install them as root, e.g. 'sudo apt-get install postgresql')."; \
	fi

# The viewer's and /docs' browser tests drive Debian's headless Chromium through its
# chromedriver (no browser download at run time); without them those tests are skipped.
browser-deps:
	@if command -v chromium >/dev/null 2>&1 && command -v chromedriver >/dev/null 2>&1; then :; \
	elif [ "$$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then \
		echo "Installing chromium and chromium-driver (for the browser tests) with apt-get"; \
		(apt-get install -y -qq --no-install-recommends chromium chromium-driver >/dev/null 2>&1 || \
		 (apt-get update -qq >/dev/null 2>&1 && \
		  apt-get install -y -qq --no-install-recommends chromium chromium-driver >/dev/null 2>&1)) || \
		echo "apt-get could not install chromium; the browser tests will be skipped"; \
	else \
		echo "No chromium + chromedriver: the browser tests will be skipped"; \
		echo "(install them as root, e.g. 'sudo apt-get install chromium chromium-driver')."; \
	fi

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

# Runtime: client + service, no torch.
install: system-deps $(BIN)/python
	@if [ ! -f $(VENV)/.installed-service ] || [ pyproject.toml -nt $(VENV)/.installed-service ]; then \
		$(BIN)/pip install -q -e '.[service]' && touch $(VENV)/.installed-service; fi

# Everything the tests need: training extra (torch pinned), dev tools.
install-dev: system-deps test-deps browser-deps $(BIN)/python
	@if [ ! -f $(VENV)/.installed-dev ] || [ pyproject.toml -nt $(VENV)/.installed-dev ]; then \
		$(BIN)/pip install -q -e '.[dev]' && touch $(VENV)/.installed-dev $(VENV)/.installed-service; fi

serve: install
	$(BIN)/suction-grasp serve --host $(HOST) --port $(PORT)

test: install-dev
	$(BIN)/python -m pytest

lint: install-dev
	$(BIN)/ruff check service clients model_export tests benchmarks
	$(BIN)/mypy service clients

bench: install
	$(BIN)/python benchmarks/bench_predict.py

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
