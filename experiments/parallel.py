"""Data parallelism through `jax.sharding`: one 1-D mesh over every device, the batch axis sharded, parameters,
optimiser state and the dataset replicated.

The trainer jits its step with replicated in/out shardings and puts one `with_sharding_constraint` on the
gathered mini-batch (`shard_batch`); XLA's SPMD partitioner then runs each device's share of the rollouts and
inserts the all-reduce of the gradients (the per-example work is independent, the loss is a mean over the
batch). The same code runs on one device (the constraint is then a no-op), so a 2-device step computes the
1-device step's numbers up to the order of floating-point reductions.

Multi-host: `maybe_initialize_distributed` calls `jax.distributed.initialize()` when the usual coordinator
variables are set (JAX_COORDINATOR_ADDRESS, or a cluster environment JAX detects itself: SLURM, Open MPI,
Kubernetes/GKE via JAX_NUM_PROCESSES + JAX_PROCESS_ID), before any other JAX call. The mesh then spans the
devices of every process (`jax.devices()`); each process feeds the same replicated data (the dataset is small
and deterministic), so no per-host input pipeline is needed. Host-side work that must happen once (building the
dataset, writing logs, checkpoints and the evaluation) runs on process 0; the others wait for it through the
coordinator's key-value store (`main_done` / `wait_for_main`), polling without a deadline, since building a
dataset or evaluating can take far longer than any fixed timeout.
"""
from __future__ import annotations

import os
import time

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

__all__ = ["DATA_AXIS", "maybe_initialize_distributed", "make_mesh", "replicated", "batch_sharding", "init_on_host",
           "shard_batch", "check_batch_divisible", "replicate", "is_main_process", "main_done", "wait_for_main",
           "host_local"]

DATA_AXIS = "data"
# NVLink multicast stays off unless a caller sets these explicitly: on shared multi-GPU hosts a program using it
# can take the host's GPUs out of service. NCCL reads them when its first communicator
# is made, which is after this import.
for _var, _off in (("NCCL_NVLS_ENABLE", "0"), ("TORCH_SYMM_MEM_DISABLE_MULTICAST", "1"), ("NVSHMEM_DISABLE_NVLS", "1")):
    os.environ.setdefault(_var, _off)
_COORDINATOR_VARS = ("JAX_COORDINATOR_ADDRESS", "COORDINATOR_ADDRESS")
_initialized = False


def maybe_initialize_distributed() -> bool:
    """jax.distributed.initialize() when a coordinator address is configured (or SLURM / OMPI multi-process
    variables are present); returns whether it ran. Safe to call twice."""
    global _initialized
    if _initialized:
        return True
    env = os.environ
    coordinator = next((env[v] for v in _COORDINATOR_VARS if env.get(v)), None)
    multi = (coordinator is not None or int(env.get("SLURM_NTASKS", "1")) > 1
             or int(env.get("OMPI_COMM_WORLD_SIZE", "1")) > 1)
    if not multi:
        return False
    kwargs = {}
    if coordinator is not None:
        kwargs["coordinator_address"] = coordinator
        if env.get("JAX_NUM_PROCESSES"):
            kwargs["num_processes"] = int(env["JAX_NUM_PROCESSES"])
        if env.get("JAX_PROCESS_ID"):
            kwargs["process_id"] = int(env["JAX_PROCESS_ID"])
    jax.distributed.initialize(**kwargs)
    _initialized = True
    return True


def make_mesh(devices=None) -> Mesh:
    """A 1-D mesh named 'data' over `devices` (default: every device of every process)."""
    devices = jax.devices() if devices is None else list(devices)
    if not devices:
        raise ValueError("make_mesh: no devices")
    return Mesh(np.asarray(devices), (DATA_AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading axis split over the 'data' axis, the rest replicated."""
    return NamedSharding(mesh, P(DATA_AXIS))


def check_batch_divisible(batch: int, mesh: Mesh, what: str = "batch") -> None:
    n = mesh.devices.size
    if batch % n:
        raise ValueError(f"{what} = {batch} must be a multiple of the number of devices ({n}) for data parallelism")


def shard_batch(tree, mesh: Mesh | None):
    """Inside jit: constrain every leaf's leading (batch) axis to be split over the mesh; no-op without a mesh
    or on one device. Scalars (no batch axis) are left alone."""
    if mesh is None or mesh.devices.size == 1:
        return tree
    spec = batch_sharding(mesh)
    return jax.tree_util.tree_map(lambda x: jax.lax.with_sharding_constraint(x, spec) if getattr(x, "ndim", 0)
                                  else x, tree)


def init_on_host(init_fn, mesh: Mesh | None = None):
    """init_fn() run on the host CPU, its result put on the default device (replicated over `mesh` when given).

    Parameter initialisation is one jitted program of many random draws, run once per run: it took 81 s on an
    H100 for `paper` (compile and run were not timed apart there), while a 2-core CPU compiles it in 20.2 s and
    draws the 54M numbers in 1.9 s (XLA's cheap code generation, `layers.init_program`; the default optimisation
    level took 30.9 s and 0.3 s on the same host). Threefry is integer arithmetic, so the keys and bits are the
    ones the GPU would draw."""
    cpu = jax.local_devices(backend="cpu")[0]     # this process's CPU (jax.devices("cpu")[0] is process 0's)
    with jax.default_device(cpu):
        out = init_fn()
    return jax.device_put(out, replicated(mesh) if mesh is not None else jax.devices()[0])


def replicate(tree, mesh: Mesh | None):
    """Host / device arrays -> arrays replicated over the mesh (device_put; no-op without a mesh)."""
    if mesh is None:
        return tree
    return jax.device_put(tree, replicated(mesh))


def host_local(tree):
    """Replicated arrays -> this process's copy as NumPy (a multi-process array cannot be fetched whole with
    device_get); other leaves as they are. For the writes process 0 does alone (checkpoints, evaluation)."""
    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            if not x.sharding.is_fully_replicated:
                raise ValueError(f"host_local: a sharded {x.shape} array has no whole copy on this process")
            x = x.addressable_data(0)
        return x
    return jax.tree_util.tree_map(one, tree)


def is_main_process() -> bool:
    """Process 0 (the only one of a single-process run) writes files, logs and progress bars."""
    return jax.process_index() == 0


def _client():
    from jax._src import distributed
    return distributed.global_state.client


_ROUNDS: dict[str, int] = {}     # how often each step name was used: every process counts the same sequence


def _key(name: str) -> str:
    """A fresh store key per use of `name` (a process that trains twice, as ablate does, waits twice)."""
    _ROUNDS[name] = _ROUNDS.get(name, 0) + 1
    return f"p3nav/{name}/{_ROUNDS[name]}"


def main_done(name: str) -> None:
    """Process 0 tells the others that the once-only step `name` has finished (no-op with one process)."""
    if jax.process_count() > 1 and is_main_process():
        _client().key_value_set(_key(name), "done")


def wait_for_main(name: str, poll_s: float = 60.0) -> float:
    """Processes other than 0 block until process 0 calls main_done(name), however long that takes (each wait
    is bounded by `poll_s` only so that an interrupt gets through); returns the seconds waited."""
    t0 = time.perf_counter()
    if jax.process_count() == 1 or is_main_process():
        return 0.0
    client, key = _client(), _key(name)
    while True:
        try:
            client.blocking_key_value_get(key, int(poll_s * 1000))
            return time.perf_counter() - t0
        except Exception as e:      # jaxlib's runtime error; only a deadline means "not yet"
            if "DEADLINE" not in str(e).upper() and "timed out" not in str(e).lower():
                raise
