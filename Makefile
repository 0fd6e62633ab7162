# Set-up and run targets. Every target installs first (idempotent), into .venv at the repository root.
VENV        ?= .venv
CONSTRAINTS ?= constraints/cpu.txt
BIN         := $(VENV)/bin
export WANDB_MODE ?= offline

.PHONY: install demo test test-fast bench clean-cache help

help:
	@echo "make demo   install, then run the main job on the embedded synthetic benchmark"
	@echo "make test   install, then run the whole test suite (slow tests included)"
	@echo "make test-fast  the suite without tests marked slow"
	@echo "make install    only install (CONSTRAINTS=$(CONSTRAINTS))"

install:
	@VENV=$(VENV) bash scripts/install.sh $(CONSTRAINTS)

demo: install
	$(BIN)/dmm-align demo

test: install
	$(BIN)/python -m pytest

test-fast: install
	$(BIN)/python -m pytest -m "not slow"

clean-cache:
	rm -rf .cache
