# make demo  — set up .venv and run the demo: the service and simulated vehicles, web view at http://127.0.0.1:8000/
# make figure4 — the paper's dataset and its Figure 4 in out/
# make test  — set up .venv and run the tests and the linter
# make bench — simulator benchmark table
# make pretrained — rebuild the models shipped in models/pretrained (about 2 minutes)
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
OUT ?= out
# Where pip finds the CPU build of torch. Empty: pip's configured indexes (this machine has the CPU
# wheel in /opt/wheels). Elsewhere: TORCH_INDEX=https://download.pytorch.org/whl/cpu
TORCH_INDEX ?=

.PHONY: setup demo figure4 test lint bench pretrained clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -c 'import sys; sys.exit("trajcast needs Python >= 3.11") if sys.version_info < (3, 11) else None'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet torch==2.13.0 $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $@

demo: setup
	$(BIN)/trajcast demo

figure4: setup
	$(BIN)/trajcast simulate --profile paper-quadrotor --flights 100 --duration 10 --seed 0 --out $(OUT)/paper-dataset
	$(BIN)/trajcast simulate --profile paper-quadrotor --scenario paper-fig4 --flights 1 --seed 4 --format csv --out $(OUT)/paper-fig4
	$(BIN)/trajcast plot flight $(OUT)/paper-fig4/flight_0000.csv --out $(OUT)/figure4.png

# pytest on two workers (pytest-xdist, a file to a worker, longest files first: tests/conftest.py):
# 7-8 minutes here instead of 14 in one process (measured 2026-12-18 on a fresh clone: 479 s and 431 s
# against 856 s). Three workers put a load of about 7 on these 2 cores and made end-to-end tests whose
# vehicles fly in real time miss their moment (one failure in 1,057 tests); two keep it near 2.
test: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest -q -n 2 --dist loadfile

bench: setup
	$(BIN)/trajcast bench sim

# The shipped models, made by trajcast's own commands: paper-quadrotor pretrained on the paper's
# dataset; bebop-like fine-tuned from it on one 100 s flight of field trajectory 1 (the hybrid
# framework). The shipped ones are removed first (so versions start at 1 and the base is the new
# model), the new ones are built in a scratch registry and copied to models/pretrained. They step at
# 0.1 s (10 Hz; stride 1): as accurate over 60 s open loop as at the simulator's 0.01 s on held-out
# flights (RMSE 0.058 vs 0.060 m, measured) and 7x cheaper to roll out, which the service needs.
PRETRAIN := $(OUT)/pretrained-build
pretrained: setup
	rm -rf $(PRETRAIN) models/pretrained
	$(BIN)/trajcast simulate --profile paper-quadrotor --flights 100 --duration 10 --seed 0 --no-progress --out $(PRETRAIN)/paper-dataset
	$(BIN)/trajcast simulate --profile bebop-like --scenario paper-field1 --flights 1 --seed 2 --format csv --no-progress --out $(PRETRAIN)/bebop-field1
	$(BIN)/trajcast train --registry $(PRETRAIN)/registry --vehicle-type paper-quadrotor --dataset $(PRETRAIN)/paper-dataset --preset fast --hparam dt_s=0.1 --hparam stride=1 --no-progress
	$(BIN)/trajcast finetune --registry $(PRETRAIN)/registry --vehicle-type bebop-like --base paper-quadrotor@1 --flight $(PRETRAIN)/bebop-field1/flight_0000.csv --no-progress
	cp -r $(PRETRAIN)/registry models/pretrained

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache
