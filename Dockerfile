# syntax=docker/dockerfile:1
# edge-buffet runtime images: runtime dependencies only (no torch), non-root, entrypoint
# `edge-buffet`, the bundled demo runnable as `docker run IMAGE run`.
#
#   docker build --target cpu    -t edge-buffet:cpu .
#   docker build --target jetson -t edge-buffet:jetson .      # on the Jetson (arm64)
#
#   docker run --rm -v "$PWD/out:/out" edge-buffet:cpu run --out /out
#   docker run --rm --runtime nvidia --device /dev/video0 -v "$PWD/out:/out" \
#       edge-buffet:jetson run --source /dev/video0 --clock wall --profile my-jetson --out /out
#   docker run --rm --runtime nvidia -v "$PWD/profiles:/profiles" edge-buffet:jetson \
#       calibrate --portfolio /opt/edge-buffet/demo/portfolio.yaml --providers tensorrt,cuda,cpu \
#       --out /profiles/my-jetson.yaml
#
# Profiles: the shipped ones are inside the package; mount more at /profiles (on
# EDGE_BUFFET_PROFILE_PATH) to use or write your own.

ARG PYTHON_IMAGE=python:3.11.10-slim-bookworm
# JetPack 6.1 (L4T r36.4, Ubuntu 22.04, CUDA 12.6, TensorRT 10, Python 3.10)
ARG L4T_IMAGE=nvcr.io/nvidia/l4t-jetpack:r36.4.0
# ONNX Runtime with the CUDA and TensorRT execution providers, built for JetPack 6
# (the Jetson AI Lab package index; pin the version your JetPack supports)
ARG JETSON_ORT_INDEX=https://pypi.jetson-ai-lab.dev/jp6/cu126
ARG JETSON_ORT=onnxruntime-gpu==1.20.0

# ---------------------------------------------------------------------------- cpu
FROM ${PYTHON_IMAGE} AS cpu
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 \
    EDGE_BUFFET_PROFILE_PATH=/profiles
WORKDIR /opt/edge-buffet
COPY pyproject.toml README.md ./
COPY edge_buffet ./edge_buffet
RUN pip install --no-cache-dir ".[cpu]" \
    && useradd --create-home --uid 10001 buffet \
    && mkdir -p /profiles /out && chown buffet /profiles /out \
    && ln -s "$(python -c 'import edge_buffet, os; print(os.path.dirname(edge_buffet.__file__))')/assets/demo" /opt/edge-buffet/demo
USER buffet
WORKDIR /home/buffet
ENTRYPOINT ["edge-buffet"]
CMD ["run", "--out", "/out"]

# ------------------------------------------------------------------------- jetson
FROM ${L4T_IMAGE} AS jetson
ARG JETSON_ORT_INDEX
ARG JETSON_ORT
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 \
    EDGE_BUFFET_PROFILE_PATH=/profiles
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3-pip python3-venv \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/edge-buffet
COPY pyproject.toml README.md ./
COPY edge_buffet ./edge_buffet
# the GPU build of ONNX Runtime first (CUDA / TensorRT providers), then the package with
# its [gpu] extra, which that build satisfies: PyPI's CPU onnxruntime is never pulled in
# over it (tests/test_packaging.py checks the resolution)
RUN python3 -m pip install --no-cache-dir --extra-index-url "${JETSON_ORT_INDEX}" "${JETSON_ORT}" \
    && python3 -m pip install --no-cache-dir ".[gpu]" \
    && python3 -c "import onnxruntime as o; p = o.get_available_providers(); print(p); assert 'CUDAExecutionProvider' in p" \
    && useradd --create-home --uid 10001 buffet \
    && usermod -aG video buffet \
    && mkdir -p /profiles /out && chown buffet /profiles /out \
    && ln -s "$(python3 -c 'import edge_buffet, os; print(os.path.dirname(edge_buffet.__file__))')/assets/demo" /opt/edge-buffet/demo
USER buffet
WORKDIR /home/buffet
ENTRYPOINT ["edge-buffet"]
CMD ["run", "--providers", "tensorrt,cuda,cpu", "--out", "/out"]
