# Each target builds .venv on its own (idempotent: pip runs again only when pyproject.toml changes).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench lint venv clean

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	@touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/breastnav demo $(ARGS)

test: $(STAMP)
	$(BIN)/python -m ruff check app mri tracking device tests examples
	$(BIN)/python -m pytest $(ARGS)

bench: $(STAMP)
	$(BIN)/breastnav bench $(ARGS)

lint: $(STAMP)
	$(BIN)/python -m ruff check app mri tracking device tests examples
	$(BIN)/python -m ruff format --check app mri tracking device tests examples

clean:
	rm -rf $(VENV) build *.egg-info
