# The rpf-highway image: every role (rpf-replay, rpf-learner, rpf-actor, rpf-eval) on CPU torch.
#
# Where a normal registry exists this builds unchanged from the repository root:
#     docker build -f deploy/Dockerfile -t localhost/rpf-highway:latest .
# BASE is any Debian-like image with python3 (3.11+) and its venv module.  On a machine with
# no image registry (this project's), deploy/build_image.sh makes one from a debootstrap root
# file system and passes BASE, WHEELS and TORCH_INDEX (see there).
ARG BASE=docker.io/library/python:3.11-slim-bookworm
FROM ${BASE}
LABEL rpf.project=rpf-highway
# Shared libraries the SUMO wheels (libsumo, eclipse-sumo) link against and do not bundle.
RUN apt-get update -qq \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
        libx11-6 libxext6 libxrender1 libgl1 libatomic1 >/dev/null \
 && rm -rf /var/lib/apt/lists/*

# torch==2.13.0 first, as a CPU build: PyPI's plain torch wheel for Linux is the multi-GB CUDA
# one, so the CPU index (download.pytorch.org) is an extra index, or WHEELS names a folder
# (mounted into the build) holding torch-2.13.0+cpu.  Either way the "+cpu" local version sorts
# above PyPI's, and the check after the install refuses a CUDA build instead of shipping 3 GB.
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ARG WHEELS=
# Behind a TLS-intercepting proxy, the CA bundle pip should trust (a file mounted into the
# build); empty: the base image's certificates.  Build arguments do not persist in the image.
ARG PIP_CERT=
ENV VIRTUAL_ENV=/opt/venv PATH=/opt/venv/bin:$PATH PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1 MPLBACKEND=Agg
RUN python3 -m venv /opt/venv \
 && pip install -q ${WHEELS:+--find-links "$WHEELS"} ${TORCH_INDEX:+--extra-index-url "$TORCH_INDEX"} torch==2.13.0 \
 && python -c "import torch, sys; sys.exit(f'torch {torch.__version__} is a CUDA build' if torch.version.cuda else 0)"

# The dependencies (read from pyproject.toml) in a layer of their own, so that a source edit
# rebuilds only the small layers below.
WORKDIR /app
COPY pyproject.toml ./
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" \
        > /tmp/requirements.txt \
 && pip install -q -r /tmp/requirements.txt && rm /tmp/requirements.txt

COPY common/ common/
COPY policy/ policy/
COPY wire/ wire/
COPY replay/ replay/
COPY learner/ learner/
COPY highway/ highway/
COPY actors/ actors/
COPY evaluation/ evaluation/
COPY deploy/ deploy/
# Compile the learner's numba kernels once here (~5 s) rather than in every new container;
# NUMBA_CACHE_DIR is handed to the unprivileged user, so a CPU that needs other code can add its own.
ENV NUMBA_CACHE_DIR=/opt/numba-cache
RUN pip install -q --no-deps . \
 && python -c "from rpf.learner import fast_pass; fast_pass.warm_up()" \
 && install -d -o 10001 -g 10001 /data/run \
 && chown -R 10001:10001 "$NUMBA_CACHE_DIR" \
 && rm -rf /app/build /app/*.egg-info

# The run directory: docker-compose.yml mounts a named volume here.  It is created above,
# owned by the user, so a fresh named volume starts out writable for it (Docker and podman copy
# the image's folder, ownership included, into an empty named volume).
USER 10001:10001
WORKDIR /data
ENV HOME=/data
CMD ["rpf-train", "--help"]
