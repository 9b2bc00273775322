# Two entry points on a fresh machine: `make demo` and `make test` (each builds .venv first).
VENV ?= .venv
PY := $(VENV)/bin/python
TORCH := torch==2.13.0  # the CPU wheel on this machine's disk; a plain "torch" would pull a CUDA build

$(PY):
	python3 -m venv $(VENV)
	$(PY) -m pip install -q $(TORCH)

.PHONY: demo quickstart test test-fast lint convergence docs bench bench-smoke bench-dist
demo: $(PY)  # the main job: the toy-car comparison, quick preset (4.4 to 8 minutes on 2 idle CPU cores: README)
	$(PY) -m pip install -q -e ".[examples]"
	$(PY) -m examples.toy_car --preset quick --out toy_car_results

quickstart: $(PY)
	$(PY) -m pip install -q -e .
	$(PY) examples/quickstart.py

test: $(PY)  # the whole suite, in one pytest worker per core (pytest-xdist), each with one torch thread
	$(PY) -m pip install -q -e ".[test]"
	OMP_NUM_THREADS=1 $(PY) -m pytest -n auto

# The unit run: every module's unit tests and the doctests, about a minute on 2 CPU cores. It leaves out the tests
# marked slow (tests/conftest.py's SLOW: seconds each): test_convergence.py and test_practical.py whole; the
# runs to a limit in test_alm.py, test_batch.py, test_shift.py, test_staged.py and test_status.py; the quickstart and
# the toy car end to end (CLI, lock and resume runs, datasets, figures, the 2000-rollout expert); Batch's Adam loops;
# the spawned ranks of test_distributed.py; vmap and a fullgraph compile; test_design.py's watch of every write.
# `make test` runs all.
test-fast: $(PY)
	$(PY) -m pip install -q -e ".[test]"
	OMP_NUM_THREADS=1 $(PY) -m pytest -q -m "not slow"

lint: $(PY)
	$(PY) -m pip install -q "ruff>=0.6"
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

convergence: $(PY)
	$(PY) -m pip install -q -e ".[test]"
	$(PY) tests/convergence_table.py --outer 1000

docs: $(PY)  # html (tutorials executed) and doctest, failing on any warning
	$(PY) -m pip install -q -e ".[docs]"
	$(PY) -m sphinx -W --keep-going -b html docs/source docs/_build/html
	$(PY) -m sphinx -W --keep-going -b doctest docs/source docs/_build/doctest

bench: $(PY)  # the table of benchmarks/README.md
	$(PY) -m pip install -q -e ".[bench]"
	$(PY) benchmarks/run.py

bench-smoke: $(PY)  # every benchmark once, untimed, so that they cannot rot
	$(PY) -m pip install -q -e ".[bench]"
	$(PY) -m pytest benchmarks -q --benchmark-disable
	OMP_NUM_THREADS=1 $(PY) -m torch.distributed.run --nproc_per_node 2 benchmarks/distributed_sync.py > /dev/null

bench-dist: $(PY)  # the sync cost of docs/source/distributed.rst: 320,000 rows, 2 gloo ranks
	$(PY) -m pip install -q -e ".[bench]"
	OMP_NUM_THREADS=1 $(PY) -m torch.distributed.run --nproc_per_node 2 benchmarks/distributed_sync.py \
		| tee benchmarks/distributed_sync.txt
