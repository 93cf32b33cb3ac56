# Two commands set everything up on a fresh machine:
#   make demo   - a distributed run of scene_b over zenoh on loopback: MCAP, PNG, GIF
#   make test   - the test suite
# Both create .venv from pyproject.toml on first use.

PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
OUT    ?= out

.PHONY: demo test test-containers bench bench-peer bench-run bench-soak bench-swarm bench-workers simulate-all clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $@

demo: $(VENV)/.installed
	@mkdir -p $(OUT)
	$(VENV)/bin/viscover demo --out-dir $(OUT)

test: $(VENV)/.installed
	$(PY) -m pytest -q

# Build the image and run docker-compose.yml (docker, else podman + podman-compose); check
# the MCAP it leaves. Says so in one line and passes where no container can run.
test-containers: $(VENV)/.installed
	$(PY) .ci/containers_test.py

bench: $(VENV)/.installed
	$(PY) -m viscover.benchmarks.bench_cells

# the peers are optional benchmark dependencies, not the project's: installed here, and
# the benchmark says in one line which one it could not import
bench-peer: $(VENV)/.installed
	-$(PY) -m pip install -q coverage-control pyvispoly
	$(PY) -m viscover.benchmarks.bench_peer

bench-run: $(VENV)/.installed
	$(VENV)/bin/viscover bench run

bench-workers: $(VENV)/.installed
	$(VENV)/bin/viscover bench workers

bench-swarm: $(VENV)/.installed
	$(VENV)/bin/viscover bench swarm

bench-soak: $(VENV)/.installed
	$(PY) -m viscover.benchmarks.bench_soak --agents 64 --steps 1000

simulate-all: $(VENV)/.installed
	@mkdir -p $(OUT)
	for s in scenarios/*.json; do n=$$(basename $$s .json); \
	  $(VENV)/bin/viscover simulate $$s --quiet --out $(OUT)/$$n.json --plot $(OUT)/$$n.png; done

clean:
	rm -rf $(VENV) $(OUT) *.egg-info .pytest_cache .hypothesis
