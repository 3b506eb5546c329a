# Fresh-machine entry points: `make serve` and `make test` create .venv, install what they need, and run.
# `make serve` installs the serve extra only; `make test` (and the other targets) everything.
VENV ?= .venv
PYTHON ?= python3
BIN := $(VENV)/bin
HASH := $(shell cat pyproject.toml | sha256sum | cut -c1-12)
SERVE_STAMP := $(VENV)/.installed-serve-$(HASH)
STAMP := $(VENV)/.installed-all-$(HASH)

.PHONY: serve test test-slow test-reliability lint bench clean

$(SERVE_STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q -e '.[serve]'
	rm -f $(VENV)/.installed-serve-* && touch $(SERVE_STAMP)

# Everything installs the serve extra too, so it stamps both.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q -e '.[serve,train,dev]'
	rm -f $(VENV)/.installed-* && touch $(STAMP) $(SERVE_STAMP)

serve: $(SERVE_STAMP)
	$(BIN)/drivepi serve

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy clients/wire.py model/generation.py model/prompts.py

test: lint
	$(BIN)/pytest -q

test-slow: $(STAMP)
	$(BIN)/pytest -q -m slow

# Everything in tests/reliability but the 10-minute soak (that one: pytest -m slow tests/reliability).
test-reliability: $(STAMP)
	$(BIN)/pytest -q tests/reliability -m 'not slow'

clean:
	rm -rf $(VENV) build dist *.egg-info
