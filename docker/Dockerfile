# CPU image of glucorl: the package, Ray and a C compiler (the simulator's kernel is compiled
# at first use on each machine, for its own CPU), in a virtual environment /opt/venv.
# Build from the repository root:
#   docker build -f docker/Dockerfile -t glucorl .
# On a machine without image registries or without PyTorch's index, the build arguments
# below name what to use instead (docker/dev-engine.sh sets them on a machine like the
# project's dev machine):
#   BASE              the base image: any Debian-like image with python3 (>= 3.10) and its venv
#                     module, e.g. python:3.11-slim (default) or an imported debootstrap
#   TORCH_INDEX_URL   the index torch comes from (default: PyTorch's CPU wheels)
#   TORCH_FIND_LINKS  a folder of wheels instead, e.g. /tmp/local: the build context's
#                     docker/local/, which only the build stage sees (leave it empty to use
#                     TORCH_INDEX_URL)
#   PIP_INDEX         the index of everything else (default: pip's, PyPI)
#   EXTRA_CA_CERTS    a PEM file in docker/local/ (its name) that pip trusts besides the
#                     base's CA certificates, for a proxy that re-signs TLS
ARG BASE=python:3.11-slim

# ---- build stage: the virtual environment -------------------------------------------------
FROM ${BASE} AS build
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG TORCH_FIND_LINKS=
ARG PIP_INDEX=
ARG EXTRA_CA_CERTS=
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_ROOT_USER_ACTION=ignore
# docker/local/ of the context (git ignores its contents): local wheels, extra CA certificates
COPY docker/local/ /tmp/local/
# The same pins as the Makefile: torch first, alone and from the CPU source (PyPI's default
# Linux wheel is the multi-GB CUDA build), then its own dependencies from the index; a
# constraint keeps every later install on exactly this torch.
RUN set -eu; \
    python3 -m venv /opt/venv; \
    echo "[global]" > /tmp/pip.conf; \
    if [ -n "$EXTRA_CA_CERTS" ]; then \
      cat /etc/ssl/certs/ca-certificates.crt "/tmp/local/$EXTRA_CA_CERTS" > /tmp/ca.pem 2>/dev/null \
        || cp "/tmp/local/$EXTRA_CA_CERTS" /tmp/ca.pem; \
      echo "cert = /tmp/ca.pem" >> /tmp/pip.conf; \
    fi; \
    if [ -n "$PIP_INDEX" ]; then echo "index-url = $PIP_INDEX" >> /tmp/pip.conf; fi; \
    echo "torch==$TORCH_VERSION" > /tmp/constraints.txt; \
    export PIP_CONFIG_FILE=/tmp/pip.conf PIP_CONSTRAINT=/tmp/constraints.txt; \
    pip=/opt/venv/bin/pip; \
    $pip install -q --upgrade pip; \
    if [ -n "$TORCH_FIND_LINKS" ]; then \
      $pip install -q --no-deps --no-index --find-links "$TORCH_FIND_LINKS" "torch==$TORCH_VERSION"; \
    else \
      $pip install -q --no-deps --index-url "$TORCH_INDEX_URL" "torch==$TORCH_VERSION"; \
    fi; \
    $pip install -q "torch==$TORCH_VERSION"; \
    /opt/venv/bin/python -c "import torch; assert not torch.version.cuda, torch.__version__"; \
    if $pip list 2>/dev/null | grep -qi '^nvidia-'; then echo "CUDA packages pulled in" >&2; exit 1; fi
# The package's dependencies (a layer that only pyproject.toml invalidates), then the package
# as a wheel (not into the venv: the image copies the venv, then installs the wheel, so that a
# change of the code rebuilds a layer of a few hundred kB, not the venv's 1.6 GB).
COPY pyproject.toml /src/
RUN set -eu; export PIP_CONFIG_FILE=/tmp/pip.conf PIP_CONSTRAINT=/tmp/constraints.txt; \
    /opt/venv/bin/python -c "import tomllib; print('\n'.join(tomllib.load(open('/src/pyproject.toml', 'rb'))['project']['dependencies']))" > /tmp/requirements.txt; \
    /opt/venv/bin/pip install -q -r /tmp/requirements.txt
COPY README.md LICENSE launch.py /src/
COPY glucorl /src/glucorl
COPY workers /src/workers
RUN PIP_CONFIG_FILE=/tmp/pip.conf PIP_CONSTRAINT=/tmp/constraints.txt \
    /opt/venv/bin/pip wheel -q --no-deps -w /wheels /src

# ---- the image: the base, a C compiler, the environment, the package ----------------------
FROM ${BASE}
RUN if ! command -v gcc > /dev/null; then \
      apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev \
      && rm -rf /var/lib/apt/lists/*; fi
COPY --from=build /opt/venv /opt/venv
COPY --from=build /wheels /tmp/wheels
COPY launch.py /app/
WORKDIR /app
# Any uid may run it (compose runs the launcher as the host's user, so that its result files
# are the user's): HOME, the kernel's cache and Ray's temp dir (/tmp) are writable by all.
ENV PATH=/opt/venv/bin:$PATH HOME=/home/glucorl GLUCORL_CACHE=/var/cache/glucorl \
    PYTHONDONTWRITEBYTECODE=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_ROOT_USER_ACTION=ignore
RUN pip install -q --no-cache-dir --no-index --no-deps /tmp/wheels/*.whl && rm -rf /tmp/wheels \
 && mkdir -p "$HOME" "$GLUCORL_CACHE" && chmod 1777 "$HOME" "$GLUCORL_CACHE" \
 && python -c "from glucorl.simulation import kernel; assert kernel.available()" \
 && chmod -R a+rwX "$GLUCORL_CACHE"

# 6379 Ray GCS, 8265 Ray dashboard, 10001 Ray client
EXPOSE 6379 8265 10001
CMD ["python", "launch.py", "--help"]
