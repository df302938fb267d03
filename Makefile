PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench clean

$(STAMP): pyproject.toml constraints.txt
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --upgrade pip
	$(BIN)/python -m pip install -c constraints.txt torch==2.13.0
	$(BIN)/python -m pip install -c constraints.txt -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/dfsb reproduce --quick --seed 0 --out out/quick

test: $(STAMP)
	$(BIN)/python -m pytest -q

BENCH_N ?= 1000 2000 4000
# the study's full SP model (with its alpha ARX) for the MPC benches, written by the full study
MPC_MODEL ?= out/full/models/sp.pt
BENCH_THREADS ?= 1 2

bench: $(STAMP) $(MPC_MODEL)
	$(BIN)/python -m pip install -c constraints.txt -e '.[bench]'
	rm -f bench/gp_speed.md
	for t in $(BENCH_THREADS); do for n in $(BENCH_N); do \
		$(BIN)/python bench/gp_speed.py --n $$n --threads $$t --table bench/gp_speed.md || exit 1; \
	done; done
	$(BIN)/python bench/sparse_speed.py --n 10000 --m 256 --json
	$(BIN)/python bench/online_speed.py --budgets 500 1000 2000 --json
	$(BIN)/python bench/mpc_speed.py --model $(MPC_MODEL) --json
	$(BIN)/python bench/mpc_casadi.py --model $(MPC_MODEL) --json

$(MPC_MODEL): | $(STAMP)
	$(BIN)/dfsb reproduce --seed 0 --out $(patsubst %/models/sp.pt,%,$(MPC_MODEL)) --threads 1

clean:
	rm -rf $(VENV) out
