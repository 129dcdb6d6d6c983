"""experiments.parallel: mesh, replicated and batch-sharded placement, and a sharded reduction equal to the
single-device one (on 2 forced host devices, in a subprocess: the device count is fixed when jax starts).
The full training step on 2 devices is checked in tests/test_train.py."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent

_SCRIPT = textwrap.dedent("""
    import json
    import jax, jax.numpy as jnp, numpy as np
    from experiments import parallel
    mesh = parallel.make_mesh()
    rng = np.random.default_rng(0)
    w = rng.normal(size=(5, 3)).astype(np.float32)
    x = rng.normal(size=(8, 5)).astype(np.float32)

    def loss(w, x, mesh):
        x = parallel.shard_batch(x, mesh)
        return jnp.mean(jnp.tanh(x @ w) ** 2)

    g2 = jax.jit(jax.grad(lambda w, x: loss(w, x, mesh)), out_shardings=parallel.replicated(mesh))
    g1 = jax.jit(jax.grad(lambda w, x: loss(w, x, None)))
    wr = parallel.replicate(w, mesh)
    xb = jax.device_put(x, parallel.batch_sharding(mesh))
    hlo = g2.lower(wr, xb).compile().as_text()
    try:
        parallel.check_batch_divisible(3, mesh)
        divisible_error = False
    except ValueError:
        divisible_error = True
    print(json.dumps({"n": len(jax.devices()), "g1": np.asarray(g1(w, x)).tolist(),
                      "g2": np.asarray(g2(wr, xb)).tolist(),
                      "x_shards": sorted(s.data.shape[0] for s in xb.addressable_shards),
                      "w_devices": len(wr.sharding.device_set), "all_reduce": "all-reduce" in hlo,
                      "divisible_error": divisible_error,
                      "distributed": parallel.maybe_initialize_distributed()}))
""")


def test_two_device_sharded_gradient_equals_single_device():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu",
               PYTHONPATH=str(ROOT))
    for v in ("JAX_COORDINATOR_ADDRESS", "COORDINATOR_ADDRESS", "SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE"):
        env.pop(v, None)
    out = subprocess.run([sys.executable, "-c", _SCRIPT], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["n"] == 2 and r["x_shards"] == [4, 4] and r["w_devices"] == 2
    assert r["all_reduce"] and r["divisible_error"] and r["distributed"] is False
    np.testing.assert_allclose(np.array(r["g2"]), np.array(r["g1"]), rtol=1e-5, atol=1e-7)
    # and an independent float64 numpy gradient
    rng = np.random.default_rng(0)
    w = rng.normal(size=(5, 3))
    x = rng.normal(size=(8, 5))
    t = np.tanh(x @ w)
    ref = x.T @ (2 * t * (1 - t ** 2)) / t.size
    np.testing.assert_allclose(np.array(r["g2"]), ref, rtol=1e-4, atol=1e-6)


def _free_port() -> int:
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_through_jax_distributed():
    """Two CPU processes joined by jax.distributed: init_on_host places the parameters from each process's own
    CPU (the first global CPU device belongs to process 0 and cannot be written from process 1), and the
    non-main process waits for process 0's once-only step however long it takes."""
    port = _free_port()
    procs = []
    for pid in (0, 1):
        env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT), JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
                   JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(pid))
        env.pop("XLA_FLAGS", None)
        procs.append(subprocess.Popen([sys.executable, "-m", "experiments.multihost_check"], cwd=ROOT, env=env,
                                      text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE))
    outs = [p.communicate(timeout=300) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err[-3000:]
    res = sorted((json.loads(out.strip().splitlines()[-1]) for out, _ in outs), key=lambda r: r["process"])
    assert [r["count"] for r in res] == [2, 2] and [r["devices"] for r in res] == [2, 2]
    assert [r["main"] for r in res] == [True, False]
    for r in res:
        assert r["local"] == [[1.0, 3.0, 5.0, 7.0]] and r["host_local"] == [1.0, 3.0, 5.0, 7.0]
    assert res[1]["waited"] >= 0.5 and res[0]["waited"] == 0.0
