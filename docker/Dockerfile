# CPU image of glucorl: the package, Ray and a C compiler (the simulator's kernel is compiled
# at first use on each machine, for its own CPU). Build from the repository root:
#   docker build -f docker/Dockerfile -t glucorl .
FROM python:3.11-slim

RUN apt-get update \
 && apt-get install -y --no-install-recommends gcc libc6-dev \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /app
# The same pins as the Makefile: torch first, here from PyTorch's CPU index (PyPI's default
# Linux wheel is the multi-GB CUDA build), then the package and its pinned dependencies.
RUN pip install --no-cache-dir torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
COPY pyproject.toml README.md launch.py ./
COPY glucorl glucorl
COPY workers workers
RUN pip install --no-cache-dir . \
 && python -c "from glucorl.simulation import kernel; assert kernel.available()"

# 6379 Ray GCS, 8265 Ray dashboard, 10001 Ray client
EXPOSE 6379 8265 10001
CMD ["python", "launch.py", "--help"]
