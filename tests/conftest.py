"""Settings for the whole suite."""

import os

if os.environ.get("PYTEST_XDIST_WORKER"):
    # `make test` runs one xdist worker per core: a worker's torch then takes one thread. With torch's default
    # (one per core) the two workers' OpenMP teams fight for the same two cores; measured, the VPL fit of
    # tests/core/test_vpl.py took 146 s under two workers against 25 s alone (docs/development.md).
    import torch

    torch.set_num_threads(1)
