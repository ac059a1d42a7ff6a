"""Data-parallel plumbing for sweeps: a one-axis device mesh, padded batch placement, gathering,
and opt-in multi-host start-up through `jax.distributed.initialize`.

One mesh axis, ``"batch"``: the batch of environments (start-pose keys, town indices) is padded to
a multiple of the device count and placed with ``NamedSharding(mesh, P("batch"))``; parameters
are replicated (``P()``). A jitted, vmapped episode over such inputs runs data-parallel: every
device steps its own slice of environments, no collective is needed until the results are
gathered back.

Multi-host (opt-in): set ``VANDERER_DISTRIBUTED=1`` (or pass ``enable=True``) and JAX's own
launcher variables (``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID``), or run
under a cluster JAX auto-detects (SLURM, Open MPI, TPU pods, ...). Every process then runs the same
script: ``jax.devices()`` lists the devices of every host, inputs are built from the same
host-side arrays on every process (`put_global`), outputs are all-gathered (`gather`). No process
pool or socket code of our own.
"""

from __future__ import annotations

import os
from typing import Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

AXIS = "batch"
ENV_FLAG = "VANDERER_DISTRIBUTED"


def _truthy(v: str | None) -> bool:
    return (v or "").strip().lower() in ("1", "true", "yes", "on")


def maybe_initialize(enable: bool | None = None, **kwargs) -> bool:
    """Start multi-host JAX if asked to (``enable``, else the ``VANDERER_DISTRIBUTED`` env var).

    Must run before the first JAX computation of the process. ``kwargs`` go to
    `jax.distributed.initialize`; unset ones come from ``JAX_COORDINATOR_ADDRESS``,
    ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID`` when those are set, else from JAX's cluster
    auto-detection. Returns True when the process is (now) part of a multi-process job.
    """
    if enable is None:
        enable = _truthy(os.environ.get(ENV_FLAG))
    if not enable:
        return False
    if jax.distributed.is_initialized():
        return True
    env = os.environ
    if "coordinator_address" not in kwargs and env.get("JAX_COORDINATOR_ADDRESS"):
        kwargs["coordinator_address"] = env["JAX_COORDINATOR_ADDRESS"]
    if "num_processes" not in kwargs and env.get("JAX_NUM_PROCESSES"):
        kwargs["num_processes"] = int(env["JAX_NUM_PROCESSES"])
    if "process_id" not in kwargs and env.get("JAX_PROCESS_ID"):
        kwargs["process_id"] = int(env["JAX_PROCESS_ID"])
    try:
        jax.distributed.initialize(**kwargs)
    except RuntimeError as e:  # typically: a JAX backend was already started in this process
        raise RuntimeError(f"jax.distributed.initialize failed ({e}); call "
                           "vanderer_jax.distributed.maybe_initialize() before any JAX computation "
                           f"(or unset {ENV_FLAG})") from e
    return True


def select_devices(devices: int | Sequence | None = None) -> list:
    """``None`` -> every device (`jax.devices()`: all hosts' devices under jax.distributed);
    an int n -> the first n; a sequence -> those devices."""
    all_devs = jax.devices()
    if devices is None:
        return list(all_devs)
    if isinstance(devices, (int, np.integer)):
        n = int(devices)
        if not 1 <= n <= len(all_devs):
            raise ValueError(f"devices={n}: this job has {len(all_devs)} device(s) "
                             f"({all_devs[0].platform}); on CPU, force more with "
                             f"XLA_FLAGS=--xla_force_host_platform_device_count=N before importing jax")
        return list(all_devs[:n])
    devs = list(devices)
    if not devs:
        raise ValueError("devices: give at least one device")
    return devs


def make_mesh(devices: int | Sequence | Mesh | None = None) -> Mesh:
    """A one-axis (``"batch"``) mesh over `select_devices(devices)` (a Mesh is returned as is)."""
    if isinstance(devices, Mesh):
        if devices.axis_names != (AXIS,):
            raise ValueError(f"mesh must have the one axis ({AXIS!r},), got {devices.axis_names}")
        return devices
    return Mesh(np.array(select_devices(devices)), (AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P(AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def round_up(n: int, d: int) -> int:
    """The smallest multiple of `d` that is >= `n`."""
    return -(-n // d) * d


def padded_size(n: int, mesh: Mesh) -> int:
    return round_up(n, mesh.size)


def pad_batch(x: np.ndarray, size: int) -> np.ndarray:
    """Pad the leading axis to `size` by repeating the last row (valid inputs: padded envs run
    real episodes whose results are dropped)."""
    x = np.asarray(x)
    if x.shape[0] == size:
        return x
    if x.shape[0] == 0 or x.shape[0] > size:
        raise ValueError(f"pad_batch: cannot pad {x.shape[0]} rows to {size}")
    return np.concatenate([x, np.repeat(x[-1:], size - x.shape[0], 0)], 0)


def put_global(x, sharding: NamedSharding) -> jax.Array:
    """A (global) jax.Array with `sharding` from a host array every process holds in full.

    `jax.make_array_from_callback` works with one process and with many (each process fills only
    its addressable shards)."""
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def put_tree(tree, sharding: NamedSharding):
    return jax.tree.map(lambda x: put_global(np.asarray(x), sharding), tree)


def gather(tree):
    """Device arrays -> host numpy (all-gathered across processes when there are several)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return jax.tree.map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))
    return jax.tree.map(np.asarray, tree)


def is_writer() -> bool:
    """Only process 0 writes result files in a multi-process job."""
    return jax.process_index() == 0


def batch_parallel(fn, n_replicated: int, n_batched: int, devices: Sequence | None = None):
    """`(call, n_devices)`: `call` is `jax.jit(fn)` with its first `n_replicated` arguments
    (pytrees: parameters) replicated and the next `n_batched` split along their leading axis over
    a one-axis mesh of `devices` (default: this process's local devices), its outputs split
    alike. The batch length must be a multiple of `n_devices` (pad first). One device: plain jit.

    For host-side bulk work over independent rows (encoding a data set): on a CPU,
    `XLA_FLAGS=--xla_force_host_platform_device_count=<cores>` gives one device per core, and a
    batch of convolutions, which one device runs on about one core, then uses them all."""
    mesh = make_mesh(list(jax.local_devices() if devices is None else devices))
    shardings = (replicated(mesh),) * n_replicated + (batch_sharding(mesh),) * n_batched
    jitted = jax.jit(fn, in_shardings=shardings, out_shardings=batch_sharding(mesh))

    def call(*args):
        if len(args) != len(shardings):
            raise TypeError(f"batch_parallel: expected {len(shardings)} arguments, got {len(args)}")
        # committed arrays (on one device) are moved to the mesh; placed ones stay where they are
        return jitted(*(jax.device_put(a, s) for a, s in zip(args, shardings)))

    return call, mesh.size
