"""Where a run's arrays live: a 1-d mesh of devices, and the batch axes laid along it.

- Training: the seed axis (the leading axis of the train state, keys, metrics and
  evaluation results) is split over the mesh. Each device trains and evaluates its own
  seeds; the compiled chunk has no communication between devices.
- The dataset is replicated on every device, so goal relabelling is a local gather
  (splitting it would turn every batch into a cross-device gather). OGBench's point-maze
  datasets are tens of MB; a run whose dataset does not fit a device's memory is refused
  before it starts (data.check_fits_device), or trains on its shards in rotation
  (mjx_gcrl.rotation: two shard groups on every device).
- Collection splits its episode batch over the mesh (padded to a multiple of the mesh
  size, the padding dropped); so does the stand-alone evaluator of one policy.

One device is a mesh of one: every run takes the same path. With several hosts, call
`jax.distributed.initialize()` first (train.py --distributed); `jax.devices()` is then
the global list and the mesh spans every host.
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

AXIS = 'devices'
"""Name of the mesh axis that seeds (training) and episodes (collection, evaluation) split over."""


def mesh_size(devices: int = 0, seeds: int | None = None) -> int:
    """How many devices a run uses. `devices` 0: all visible ones, or, with `seeds`, the most
    of them that split the seeds evenly. An explicit count must exist and divide `seeds`."""
    visible = jax.device_count()
    if devices < 0:
        raise ValueError(f'devices must be >= 0 (0 = all visible), got {devices}')
    if devices > visible:
        raise ValueError(f'devices={devices} but only {visible} device(s) are visible ({jax.devices()[0].platform}); '
                         f'pass --devices {visible} or fewer (0 = all)')
    if devices == 0:
        return max(d for d in range(1, visible + 1) if seeds is None or seeds % d == 0)
    if seeds is not None and seeds % devices:
        raise ValueError(f'seeds ({seeds}) must be a multiple of devices ({devices}): each device trains the same '
                         f'number of seeds. Pass --seeds {devices * -(-seeds // devices)}, or --devices with a '
                         f'divisor of {seeds} (0 picks the largest that is visible)')
    return devices


def make_mesh(num_devices: int | None = None) -> Mesh:
    """A 1-d mesh over the first `num_devices` devices (None or 0: all visible)."""
    devices = jax.devices()
    n = num_devices or len(devices)
    if n > len(devices):
        raise ValueError(f'asked for a mesh of {n} devices, only {len(devices)} are visible')
    return Mesh(np.asarray(devices[:n]), (AXIS,))


def spread(mesh: Mesh) -> NamedSharding:
    """Leading axis split over the mesh, the rest of each array whole."""
    return NamedSharding(mesh, P(AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def constrain_spread(tree, mesh: Mesh):
    """Inside jit: split the leading axis of every leaf over the mesh."""
    return jax.lax.with_sharding_constraint(tree, spread(mesh))


def constrain_replicated(tree, mesh: Mesh):
    """Inside jit: a whole copy of every leaf on every device of the mesh."""
    return jax.lax.with_sharding_constraint(tree, replicated(mesh))


def put(tree, sharding: NamedSharding):
    """Host values (numpy or jax arrays) -> global arrays with `sharding`. Every process must
    pass the same values (they do: the same files and seeds); each only writes its own devices."""
    def one(x):
        x = np.asarray(x)
        if sharding.spec and x.shape[0] % sharding.mesh.size:
            raise ValueError(f'cannot split a leading axis of {x.shape[0]} over {sharding.mesh.size} devices')
        return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])
    return jax.tree.map(one, tree)


def put_spread(tree, mesh: Mesh):
    return put(tree, spread(mesh))


def put_replicated(tree, mesh: Mesh):
    return put(tree, replicated(mesh))


def to_host(tree):
    """Global arrays -> numpy on this process (gathering the shards held by other hosts)."""
    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            x = jax.jit(lambda a: a, out_shardings=x.sharding.update(spec=P()))(x)
        return np.asarray(x)
    return jax.tree.map(one, tree)


def pad_leading(tree, multiple: int):
    """Pad the leading axis of every leaf to a multiple of `multiple` by repeating its last
    row (jit-safe: shapes are static). The caller drops the padding."""
    def one(x):
        extra = -x.shape[0] % multiple
        return x if not extra else jax.numpy.concatenate([x, jax.numpy.repeat(x[-1:], extra, axis=0)])
    return jax.tree.map(one, tree)


def host_memory() -> int:
    """Physical memory of this host, in bytes."""
    return os.sysconf('SC_PAGE_SIZE') * os.sysconf('SC_PHYS_PAGES')


def device_memory(device=None) -> int:
    """Bytes XLA may allocate on `device` (default: this process's first): the allocator's
    limit on a GPU or TPU (75% of the card under XLA's default preallocation); on the CPU,
    which has no such limit, the host's physical memory."""
    device = device or jax.local_devices()[0]
    stats = device.memory_stats() if hasattr(device, 'memory_stats') else None
    return int(stats['bytes_limit']) if stats and 'bytes_limit' in stats else host_memory()


def initialize_distributed() -> None:
    """`jax.distributed.initialize()` for a multi-host run; call it before anything touches a
    device. jax reads the coordinator from JAX_COORDINATOR_ADDRESS (and finds everything itself
    under SLURM, Open MPI, Kubernetes or on Cloud TPU); the process count and this process's
    id are taken from JAX_NUM_PROCESSES and JAX_PROCESS_ID when they are set."""
    def env(name):
        return int(os.environ[name]) if os.environ.get(name) else None
    jax.distributed.initialize(num_processes=env('JAX_NUM_PROCESSES'), process_id=env('JAX_PROCESS_ID'))
