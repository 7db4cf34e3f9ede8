# Two commands on a fresh clone: `make run` and `make test`. Both build .venv first if needed.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test lint bench bench-all demo clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/ik-service $(ARGS)

lint: $(STAMP)
	$(BIN)/ruff check service clients schemas tests bench docker
	$(BIN)/ruff format --check service clients schemas tests bench docker
	$(BIN)/mypy

test: lint
	$(BIN)/python -m pytest -q $(PYTEST_ARGS)

bench: $(STAMP)
	$(BIN)/python -m pip install --quiet -e ".[dev,bench]"
	$(BIN)/python bench/ik_bench.py $(ARGS)

# Every benchmark: IK solver vs ik_LM, service end to end, streaming sessions, tracing overhead,
# start-up with registered models.
bench-all: bench
	$(BIN)/python bench/e2e_bench.py
	$(BIN)/python bench/session_bench.py
	$(BIN)/python bench/trace_bench.py
	$(BIN)/python bench/persist_bench.py

# make demo: ik-service with tracing to a file, a figure eight streamed to panda for 10 s, then an
# .rrd to open with `rerun FILE`. DEMO_ENDPOINT keeps it off `make run`'s port.
DEMO_DIR ?= bench/out/demo
DEMO_ENDPOINT ?= tcp/127.0.0.1:7448
demo: $(STAMP)
	@rm -rf $(DEMO_DIR) && mkdir -p $(DEMO_DIR)
	@set -e; \
	$(BIN)/ik-service --models panda --workers 1 --listen $(DEMO_ENDPOINT) --no-data-dir \
	  --rerun-save $(DEMO_DIR) 2> $(DEMO_DIR)/service.log & pid=$$!; \
	trap 'kill $$pid 2>/dev/null || true' EXIT; \
	for i in $$(seq 600); do \
	  grep -q '"ready"' $(DEMO_DIR)/service.log && break; \
	  kill -0 $$pid 2>/dev/null || { cat $(DEMO_DIR)/service.log; exit 1; }; \
	  sleep 0.2; \
	done; \
	grep -q '"ready"' $(DEMO_DIR)/service.log || { echo "ik-service did not start"; exit 1; }; \
	$(BIN)/python clients/examples/stream_figure_eight.py --connect $(DEMO_ENDPOINT) \
	  --model panda --duration 10; \
	kill -TERM $$pid; \
	for i in $$(seq 300); do kill -0 $$pid 2>/dev/null || break; sleep 0.1; done; \
	trap - EXIT; \
	$(BIN)/rerun rrd optimize $(DEMO_DIR)/ik-service-*.rrd -o $(DEMO_DIR)/figure_eight.rrd \
	  2> $(DEMO_DIR)/optimize.log; \
	rm $(DEMO_DIR)/ik-service-*.rrd; \
	$(BIN)/rerun rrd verify $(DEMO_DIR)/figure_eight.rrd; \
	echo "trace: $(DEMO_DIR)/figure_eight.rrd  (open it with: $(BIN)/rerun $(DEMO_DIR)/figure_eight.rrd)"

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
