# The curripo service. No Docker engine runs on the development machines, so this file is kept
# simple and mirrors the Makefile's install steps; build with `docker build -t curripo .`.
FROM python:3.11-slim

ENV PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1 \
    CURRIPO_DATA_DIR=/data CURRIPO_HOST=0.0.0.0 CURRIPO_PORT=8000
WORKDIR /srv/curripo

# torch first, the CPU build, pinned (an unpinned torch pulls several GB of CUDA)
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

COPY pyproject.toml README.md ./
COPY curripo_core ./curripo_core
COPY app ./app
COPY curripo_client ./curripo_client
# the pages (app/static) and the migrations (app/migrations) are package data: a plain install serves
RUN pip install .

VOLUME /data
EXPOSE 8000
# migrations run at start (alembic upgrade head); the admin token is printed once and kept in /data.
# The worker's local Ray keeps a 100 MB object store in /dev/shm: run with --shm-size=256m (Docker's default
# is 64 MB, and Ray then falls back to /tmp, slower), or set CURRIPO_RAY_ADDRESS to a cluster.
CMD ["curripo", "serve"]
