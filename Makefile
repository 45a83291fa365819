# Two commands set everything up on a fresh machine: `make demo` and `make test`.
# Both create (or reuse) the virtual environment in $(VENV) and install what they need.

PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
OUT    ?= edge-buffet-out
# The KITTI tracking data beside the checkout when there is one, else the bundled subset.
KITTI_ROOT ?= $(if $(wildcard ../shared/data/kitti-tracking/seqmap.txt),../shared/data/kitti-tracking,tests/data/kitti-tracking)

.PHONY: demo demo-assets test lint bench clean install install-dev

$(PY):
	$(PYTHON) -m venv $(VENV)

$(VENV)/.runtime-installed: pyproject.toml | $(PY)
	$(PY) -m pip install --quiet --disable-pip-version-check -e .
	touch $@

$(VENV)/.dev-installed: pyproject.toml | $(PY)
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[dev,train]'
	touch $@ $(VENV)/.runtime-installed

install: $(VENV)/.runtime-installed
install-dev: $(VENV)/.dev-installed

# The main job on the bundled default. Until the runtime lands this is the best
# end-to-end path that exists: build the KITTI prediction table from the recorded
# camera (RRC) and lidar (PointRCNN) detections and print its per-detector AP table.
demo: $(VENV)/.runtime-installed
	@mkdir -p $(OUT)
	$(PY) -m edge_buffet table build --from kitti --root $(KITTI_ROOT) --out $(OUT)/kitti-table.npz
	$(PY) -m edge_buffet table show $(OUT)/kitti-table.npz

# Rebuild the bundled demo buffet from scratch: synthetic data, four detectors, ONNX
# export with parity, the demo table and the model card (about an hour on 2 cores).
demo-assets: $(VENV)/.dev-installed
	bash export/demo_assets.sh
	bash export/demo_card.sh

lint: $(VENV)/.dev-installed
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

test: lint
	$(VENV)/bin/pytest

bench: $(VENV)/.dev-installed
	$(PY) bench/bench_ap.py --kitti $(KITTI_ROOT)
	$(PY) bench/bench_table.py

clean:
	rm -rf $(OUT) .pytest_cache .mypy_cache .ruff_cache
