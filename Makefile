# csa_lightning: `make demo` and `make test` work on a fresh machine with Python 3.11.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
EXTRAS ?= test,maniskill

.PHONY: install demo test smoke bench tensorboard clean

install: $(STAMP)   ## create .venv and install (torch pinned by constraints.txt)

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt -e ".[$(EXTRAS)]"
	touch $(STAMP)

demo: install       ## collect, train teacher + forward model, distil the student, evaluate (lander)
	$(BIN)/python -m csa_lightning fit --config conf/lander.yaml

test: install       ## the test suite
	$(BIN)/python -m pytest -q

smoke: install      ## the same chain at toy size (~3-5 minutes)
	$(BIN)/python -m csa_lightning fit --config conf/smoke/lander.yaml

bench: install      ## latency and training-throughput benchmarks (JSON on stdout)
	$(BIN)/python bench/latency.py
	$(BIN)/python bench/throughput.py

tensorboard: install
	$(BIN)/tensorboard --logdir runs/

clean:
	rm -rf runs/smoke data/smoke .pytest_cache
