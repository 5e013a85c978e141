# LaPose Studio developer entry points.  Every target creates/updates .venv first.
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: venv test demo clean-venv

venv: $(STAMP)

# Re-install only when the pins or the project metadata change (a second run is instant).
$(STAMP): constraints.txt pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade "pip>=24"
	$(BIN)/python -m pip install --quiet -c constraints.txt -e ".[render,ray,test]"
	@touch $(STAMP)

test: venv
	$(BIN)/python -m pytest -q

demo: venv
	$(BIN)/lapose run

clean-venv:
	rm -rf $(VENV)
