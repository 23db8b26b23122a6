# semmap: `make demo` runs the main job on the embedded sample; `make test` runs the whole suite.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
SEMMAP_REALDATA ?= $(abspath ../shared/realdata)
export SEMMAP_REALDATA
# The Label Studio server the annotate tests start lives in its own venv, never in semmap's.
LS_VENV := .venv-labelstudio
LS_STAMP := $(LS_VENV)/.installed
SEMMAP_LABEL_STUDIO ?= $(abspath $(LS_VENV))/bin/label-studio
export SEMMAP_LABEL_STUDIO

.PHONY: install labelstudio chromium demo test lint typecheck pytest freeze clean

install: $(STAMP)

# System library open3d needs (libusb), installed only when missing; then the venv with pinned versions.
$(STAMP): setup.cfg constraints.txt pyproject.toml
	@if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0.so.0; then \
		echo "installing libusb-1.0-0 (needed by open3d)"; \
		(apt-get update -qq && apt-get install -y -qq libusb-1.0-0) >/dev/null || \
		{ echo "could not install libusb-1.0-0: run 'apt-get install -y libusb-1.0-0' as root"; exit 1; }; \
	fi
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -c constraints.txt -e '.[dev]'
	@touch $(STAMP)

# Label Studio 1.23.2 and its exact dependencies (about 1 GB, 80-100 s); only the tests use it.
labelstudio: $(LS_STAMP)

$(LS_STAMP): tests/labelstudio_constraints.txt
	@test -x $(LS_VENV)/bin/python || $(PYTHON) -m venv $(LS_VENV)
	$(LS_VENV)/bin/python -m pip install --quiet --disable-pip-version-check -c tests/labelstudio_constraints.txt label-studio
	@touch $(LS_STAMP)

# Headless Chromium for the report tests (they load report.html in it), installed only when missing.
chromium:
	@if ! command -v chromium >/dev/null 2>&1; then \
		echo "installing chromium (the report tests load the HTML report in it)"; \
		(apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium) >/dev/null || \
		{ echo "could not install chromium: run 'apt-get install -y chromium' as root"; exit 1; }; \
	fi

demo: install
	$(BIN)/semmap demo --out demo_out

lint: install
	$(BIN)/ruff check toolkit annotate training replay reports tests
	$(BIN)/ruff format --check toolkit annotate training replay reports tests

typecheck: install
	$(BIN)/mypy toolkit

pytest: install labelstudio chromium
	$(BIN)/python -m pytest -q

test: lint typecheck pytest

freeze: install
	$(BIN)/python -m pip freeze --exclude-editable | sed -E 's/^(torch|torchvision)==([0-9.]+)\+cu[0-9]+/\1==\2/' > constraints.txt.new
	@{ echo "# Exact versions CI and 'make install' use (pip -c constraints.txt). Regenerate with 'make freeze'."; cat constraints.txt.new; } > constraints.txt && rm constraints.txt.new

clean:
	rm -rf $(VENV) $(LS_VENV) demo_out .pytest_cache .mypy_cache .ruff_cache *.egg-info
