# dmm-align on a CUDA base (default) or a CPU base:
#   docker build -t dmm-align .
#   docker build --build-arg BASE=python:3.11-slim --build-arg CONSTRAINTS=constraints/cpu.txt -t dmm-align:cpu .
#   docker run --gpus all -v /data:/data dmm-align train trainer=gpu data=7scenes data.raw_root=/data/7scenes
ARG BASE=nvidia/cuda:12.4.1-cudnn-runtime-ubuntu22.04
FROM ${BASE}

ARG CONSTRAINTS=
ENV DEBIAN_FRONTEND=noninteractive \
    WANDB_MODE=offline \
    PIP_NO_CACHE_DIR=1 \
    VENV=/opt/venv

RUN apt-get update && apt-get install -y --no-install-recommends \
        python3 python3-venv python3-pip libusb-1.0-0 libgl1 libgomp1 ca-certificates gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
COPY pyproject.toml README.md ./
COPY scripts ./scripts
COPY constraints ./constraints
COPY dmm_align ./dmm_align
COPY conf ./conf
COPY ablations ./ablations
RUN bash scripts/install.sh ${CONSTRAINTS}

ENV PATH=/opt/venv/bin:${PATH}
ENTRYPOINT ["dmm-align"]
CMD ["--help"]
