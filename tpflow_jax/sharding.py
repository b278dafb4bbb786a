"""Device mesh and shardings for data-parallel training on JAX's own engine (jax.sharding).

The batch's leading (task) axis is split over the mesh axis "data"; parameters are replicated
or, with train.param_sharding="fsdp", split along their largest divisible axis.
"""
from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

DATA_AXIS = "data"


def maybe_initialize_distributed() -> bool:
    """Call jax.distributed.initialize when the standard multi-host variables are set."""
    if os.environ.get("JAX_COORDINATOR_ADDRESS"):
        jax.distributed.initialize(
            coordinator_address=os.environ["JAX_COORDINATOR_ADDRESS"],
            num_processes=int(os.environ.get("JAX_NUM_PROCESSES", "1")),
            process_id=int(os.environ.get("JAX_PROCESS_ID", "0")))
        return True
    if os.environ.get("SLURM_JOB_ID") and int(os.environ.get("SLURM_NTASKS", "1")) > 1:
        jax.distributed.initialize()
        return True
    return False


def make_mesh(devices=None) -> Mesh:
    """1-D mesh over all (or the given) devices."""
    devices = np.asarray(devices if devices is not None else jax.devices())
    return Mesh(devices.reshape(-1), (DATA_AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P(DATA_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def _fsdp_spec(shape: tuple, n: int) -> P:
    axes = sorted(range(len(shape)), key=lambda a: -shape[a])
    for a in axes:
        if shape[a] % n == 0 and shape[a] >= n:
            spec = [None] * len(shape)
            spec[a] = DATA_AXIS
            return P(*spec)
    return P()


def state_shardings(abstract_state, mesh: Mesh, mode: str):
    """Sharding pytree for a train state: everything replicated, or params/opt-state sharded (fsdp)."""
    n = mesh.devices.size
    if mode == "replicated" or n == 1:
        return jax.tree.map(lambda _: replicated(mesh), abstract_state)
    return jax.tree.map(lambda x: NamedSharding(mesh, _fsdp_spec(tuple(x.shape), n)), abstract_state)


def put_batch(batch, mesh: Mesh):
    """Place a host batch (numpy, identical on every process) as global arrays sharded on axis 0."""
    n = mesh.devices.size
    sharding = batch_sharding(mesh)

    def place(x):
        x = np.asarray(x)
        if x.shape[0] % n:
            raise ValueError(f"batch leading dimension {x.shape[0]} is not divisible by the {n} devices of the mesh; "
                             "set train.num_tasks to a multiple of the device count")
        return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])

    return jax.tree.map(place, batch)
