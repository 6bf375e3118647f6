"""Settings for the whole suite."""

import os

# numpy's OpenBLAS on one thread, set before numpy loads it: the PPO's hand-written gradients are numpy matmuls,
# and OpenBLAS on 2 threads gives other last bits than on 1 (measured: a traversal's stage differed), while a Ray
# task and every experiment run on one (curripo_core.compute.RAY_ENV; OMP_NUM_THREADS=1 in docs/runs). Torch's
# own threads are set below.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
# the service's stages run in the worker process unless a test asks for Ray (Settings.compute, whose default is
# "ray": tests/app/test_ray_worker.py runs it); every other test would start a local Ray of its own (~4 s each)
os.environ.setdefault("CURRIPO_COMPUTE", "local")

if os.environ.get("PYTEST_XDIST_WORKER"):
    # `make test` runs one xdist worker per core: a worker's torch then takes one thread. With torch's default
    # (one per core) the two workers' OpenMP teams fight for the same two cores; measured, the VPL fit of
    # tests/core/test_vpl.py took 146 s under two workers against 25 s alone (docs/development.md).
    import torch

    torch.set_num_threads(1)
