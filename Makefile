# make demo  - install into .venv and run the seed's examples
# make test  - install into .venv (with test extras) and run the whole suite
# make bench - run the benchmarks (benchmarks/README.md)
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/circlepose demo

# numba's on-disk cache does not see edits to functions inlined from other
# files, so tests always start from a fresh compile.
test: $(STAMP)
	find src -name '*.nbi' -delete -o -name '*.nbc' -delete
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_circle_pose.py
	$(BIN)/python benchmarks/bench_camera.py
	$(BIN)/python benchmarks/bench_ellipses.py
	$(BIN)/python benchmarks/bench_edges.py
	$(BIN)/python benchmarks/bench_small_dots.py
	$(BIN)/python benchmarks/bench_calibration.py
	$(BIN)/python benchmarks/bench_edge_noise.py
	$(BIN)/python benchmarks/bench_asymmetric.py
	$(BIN)/python benchmarks/bench_tsai_image.py
	$(BIN)/python benchmarks/bench_locate.py
	$(BIN)/python benchmarks/bench_fit.py
	$(BIN)/python benchmarks/bench_concentric.py

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis
