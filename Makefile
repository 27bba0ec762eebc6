# The README's two commands: `make demo` and `make test`. Both start with `make install`.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp

.PHONY: install demo test bench clean cli-doc

install: $(STAMP)

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

# Reinstall when the project's dependency list or one of its C sources changes (the install builds them in
# place). A plain pip install (no uv/poetry) so torch comes from the machine's wheel cache where there is one.
# Azurite (Azure Blob Storage's emulator, for the az:// tests) comes from npm; without it those tests are skipped.
# Chromium (the report's browser test) comes from apt-get where the machine has it; never `playwright install`,
# which downloads a browser build of its own.
$(STAMP): pyproject.toml defm_data/format/_counts.c defm_data/data/_log1p3.c | $(BIN)/python
	$(BIN)/python -m pip install -q -e ".[all]"
	@if command -v npm >/dev/null 2>&1; then \
		npm install --prefix $(VENV)/azurite --no-audit --no-fund --silent azurite@3 \
			|| echo "npm could not install Azurite: the az:// tests will be skipped"; \
	else echo "npm not found: the az:// tests (Azurite) will be skipped"; fi
	@if [ -x /usr/bin/chromium ]; then :; \
	elif command -v apt-get >/dev/null 2>&1; then \
		echo "installing Debian's chromium (the report's browser test drives it with playwright)"; \
		DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >/dev/null 2>&1 \
			|| { apt-get update -q >/dev/null 2>&1 && DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >/dev/null 2>&1; } \
			|| echo "apt-get could not install chromium (not root?): the browser test will be skipped"; \
	else echo "no /usr/bin/chromium and no apt-get: install Chromium (or set DEFM_CHROMIUM to one) for the browser test"; fi
	touch $(STAMP)

demo: install
	$(BIN)/python -m defm_data.demo --out demo_out

test: install
	$(BIN)/python -m pytest -q -p no:cacheprovider tests

bench: install
	$(BIN)/python benchmarks/bench_codec.py
	$(BIN)/python benchmarks/bench_convert.py

cli-doc: install
	$(BIN)/python -m defm_data.cli.docs > cli.md

clean:
	rm -rf demo_out
