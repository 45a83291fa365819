# Two commands set everything up on a fresh machine: `make demo` and `make test`.
# Both create (or reuse) the virtual environment in $(VENV) and install what they need.

PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
OUT    ?= edge-buffet-out
# The KITTI tracking data beside the checkout when there is one, else the bundled subset.
KITTI_ROOT ?= $(if $(wildcard ../shared/data/kitti-tracking/seqmap.txt),../shared/data/kitti-tracking,tests/data/kitti-tracking)
# its test sequences, where it has them (the bundled subset has none of them: all it holds)
comma := ,
KITTI_TEST ?= $(if $(wildcard $(KITTI_ROOT)/label_02/0007.txt),--sequences 0007$(comma)0008$(comma)0009$(comma)0010)

.PHONY: demo evaluate demo-assets test lint bench clean install install-dev

$(PY):
	$(PYTHON) -m venv $(VENV)

$(VENV)/.runtime-installed: pyproject.toml | $(PY)
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[cpu]'
	touch $@

$(VENV)/.dev-installed: pyproject.toml | $(PY)
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[cpu,dev,train,scale]'
	touch $@ $(VENV)/.runtime-installed

install: $(VENV)/.runtime-installed
install-dev: $(VENV)/.dev-installed

# The main job on the bundled default: `edge-buffet run` with no arguments, i.e. the
# demo buffet on a synthetic day-to-night stream (RGB + lidar) under the Jetson AGX Xavier
# profile on a simulated device clock; outputs (frames.jsonl, summary.json) in $(OUT)/.
demo: $(VENV)/.runtime-installed
	$(PY) -m edge_buffet run --out $(OUT) --overwrite

# Every policy evaluated offline (paper Table III layout, with the hindsight oracle and
# plots): the demo buffet on a 30 s synthetic stream, then the KITTI table's test
# sequences (the committed policies were trained and validated on the others).
DEMO_PORTFOLIO ?= edge_buffet/assets/demo/portfolio.yaml
evaluate: $(VENV)/.runtime-installed
	@mkdir -p $(OUT)
	@[ -f $(OUT)/stream/annotations.json ] || $(PY) -m edge_buffet dataset synth --preset stream --frames 300 --out $(OUT)/stream --quiet
	$(PY) -m edge_buffet table build --portfolio $(DEMO_PORTFOLIO) --data $(OUT)/stream --out $(OUT)/stream-table.npz --quiet
	$(PY) -m edge_buffet evaluate --table $(OUT)/stream-table.npz --profile jetson-agx-xavier \
	    --lighting resnet50-fpn-lidar,fbnet-rgb --without resnet50-fpn-lidar --out $(OUT)/evaluate
	$(PY) -m edge_buffet table build --from kitti --root $(KITTI_ROOT) --out $(OUT)/kitti-table.npz --quiet
	$(PY) -m edge_buffet evaluate --table $(OUT)/kitti-table.npz --profile kitti-buffet \
	    $(KITTI_TEST) --policy examples/kitti/policy-coco.onnx --policy examples/kitti/policy-0.5.onnx \
	    --policy examples/kitti/policy-0.7.onnx --out $(OUT)/kitti-evaluate

# Rebuild the bundled demo buffet from scratch: synthetic data, four detectors, ONNX
# export with parity, the demo table and the model card: about 85 min on the 2-core AMD
# EPYC VM (2026-12-25: data 5, four trainings 59, exports 1, the 72-sequence table 18;
# see the model card).
demo-assets: $(VENV)/.dev-installed
	bash export/demo_assets.sh
	bash export/demo_card.sh

lint: $(VENV)/.dev-installed
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

# FFmpeg is the real peer of the live-stream tests (tests/test_live_peers.py) and Chromium
# opens the live view (tests/test_live_view.py): installed here from Debian's packages when
# they are missing and apt-get can (as root), else those tests are skipped
test: lint
	@command -v ffmpeg >/dev/null && command -v chromium >/dev/null || { command -v apt-get \
	    >/dev/null && [ "$$(id -u)" = 0 ] && apt-get update -qq && DEBIAN_FRONTEND=noninteractive \
	    apt-get install -y -qq ffmpeg chromium >/dev/null; } \
	    || echo "ffmpeg or chromium not installed: the live peer and browser tests are skipped"
	$(VENV)/bin/pytest

# every benchmark, side by side in one run, into bench/REPORT.md
bench: $(VENV)/.dev-installed
	$(PY) bench/report.py --kitti $(KITTI_ROOT)

clean:
	rm -rf $(OUT) .pytest_cache .mypy_cache .ruff_cache
