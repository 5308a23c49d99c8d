# syntax=docker/dockerfile:1
# The Next Forcing trainer for CUDA machines: `worker` and `coordinator`
# built with candle's CUDA backend and NCCL (--features cuda), in a slim
# Debian runtime that carries only the CUDA libraries they load.
#
#   docker build -f deploy/docker/Dockerfile -t nf-train:latest .
#   docker run --gpus all nf-train:latest worker check-device --dtype bf16
#
# Build stage: scripts/cuda-toolchain.sh (the project's recipe, also used on
# the CI machine) unpacks NVIDIA's CUDA 13.0 wheels from PyPI and a link-time
# libcuda stub; no GPU and no CUDA base image are needed to build.
# Runtime: the host's driver provides libcuda.so.1 (NVIDIA Container Toolkit,
# `--gpus`; on Kubernetes the device plugin). Driver >= 580 (CUDA 13.0).
#
# The context is the repository root; .dockerignore beside this file keeps
# target/ and runs/ out of it.

ARG RUST_VERSION=1.88
ARG DEBIAN=bookworm

FROM rust:${RUST_VERSION}-${DEBIAN} AS build
# python3-pip fetches the CUDA wheels; unzip unpacks them; gcc builds the stub
# hadolint ignore=DL3008
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3-pip unzip \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY scripts/cuda-toolchain.sh scripts/cuda-toolchain.sh
# pip on Debian 12 refuses system-wide installs without this; only downloads happen
ENV PIP_BREAK_SYSTEM_PACKAGES=1
RUN scripts/cuda-toolchain.sh /opt/nf-cuda
COPY . .
# CUDA_COMPUTE_CAP=90 (H100/H200) comes from env.sh; override for other cards
SHELL ["/bin/bash", "-o", "pipefail", "-c"]
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    source /opt/nf-cuda/env.sh \
 && cargo build --release --locked --features cuda -p nf-worker -p nf-coordinator \
 && install -D -m 0755 target/release/worker target/release/coordinator -t /out/bin
# the CUDA libraries the binaries load at run time (not the libcuda stub)
RUN mkdir -p /out/lib \
 && for f in libcudart.so.13 libcublas.so.13 libcublasLt.so.13 libcurand.so.10 libnvrtc.so.13; do \
      cp -L "/opt/nf-cuda/nvidia/cu13/lib/$f" /out/lib/; \
    done \
 && cp -L /opt/nf-cuda/nvidia/nccl/lib/libnccl.so.2 /out/lib/ \
 && find /opt/nf-cuda/nvidia/cu13/lib -name 'libnvrtc-builtins.so*' -exec cp -L {} /out/lib/ \;

FROM debian:${DEBIAN}-slim AS runtime
# hadolint ignore=DL3008
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates tini \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --create-home --uid 1000 --user-group nf
COPY --from=build /out/lib/ /usr/local/lib/nf-cuda/
COPY --from=build /out/bin/ /usr/local/bin/
COPY configs/ /etc/nf/configs/
# the CUDA libraries above; libcuda.so.1 comes from the host driver
ENV LD_LIBRARY_PATH=/usr/local/lib/nf-cuda \
    NVIDIA_VISIBLE_DEVICES=all \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility \
    RUST_LOG=info
USER 1000:1000
WORKDIR /home/nf
# worker /metrics (9400 + local rank), coordinator rendezvous and metrics
EXPOSE 9400 29400 9399
# tini forwards SIGTERM to the worker, which checkpoints and exits 6
ENTRYPOINT ["/usr/bin/tini", "--"]
CMD ["worker", "--help"]
