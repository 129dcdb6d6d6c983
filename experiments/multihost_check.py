"""A two-process start through jax.distributed, as `experiments.train` does it, on a tiny array program:
`JAX_COORDINATOR_ADDRESS=HOST:PORT JAX_NUM_PROCESSES=N JAX_PROCESS_ID=I python -m experiments.multihost_check`.

Each process initialises a small tree on its own CPU and places it replicated over every process's devices
(`parallel.init_on_host`, the parameter initialisation path), runs one jitted program on it, and process 0 does a
once-only step of SLEEP seconds (default 1) while the others wait for it (`parallel.wait_for_main`, polling in
0.2 s slices). Prints one JSON line: process index and count, global devices, the local result, seconds waited.
Used by tests/test_parallel.py (two CPU processes) and experiments/gpu_multihost.sh (one GPU per process).
"""
from __future__ import annotations

import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from . import parallel


def main() -> dict:
    assert parallel.maybe_initialize_distributed(), "set JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID"
    mesh = parallel.make_mesh()
    x = parallel.init_on_host(lambda: jnp.arange(4.0) * 2.0, mesh)
    y = jax.jit(lambda v: v + 1.0, out_shardings=parallel.replicated(mesh))(x)
    local = [np.asarray(s.data).tolist() for s in y.addressable_shards]
    if parallel.is_main_process():
        time.sleep(float(os.environ.get("SLEEP", "1")))
        parallel.main_done("step")
        waited = 0.0
    else:
        waited = parallel.wait_for_main("step", poll_s=0.2)
    out = {"process": jax.process_index(), "count": jax.process_count(), "devices": len(jax.devices()),
           "platform": jax.devices()[0].platform, "local": local, "main": parallel.is_main_process(),
           "waited": waited, "host_local": np.asarray(parallel.host_local(y)).tolist()}
    print(json.dumps(out), flush=True)
    return out


if __name__ == "__main__":
    main()
