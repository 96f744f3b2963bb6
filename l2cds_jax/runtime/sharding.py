"""Training and collection across devices, on jax.sharding.

One 2-D device mesh, axes ("members", "data"):

* **members**: the vmapped members of a batch experiment (the ablation's 30) are split over
  this axis; each device trains its share inside the same jitted program (`jax.vmap`'s
  `spmd_axis_name`). Nothing is communicated between member groups but the logged metrics.
* **data**: within a member, each device draws and encodes its slice of the batch; the NN
  term needs the whole batch, so XLA gathers the (small: batch x latent) codes for the
  nearest-neighbour search, and the gradient is reduced over the axis, so it equals the
  one-device gradient (to float reassociation).

The mesh uses every device it is given: as many member groups as divide the member count,
and the rest for data (the batch must divide by it). Collection shards episodes over all
devices. With several processes (`jax.distributed`, joined by hosts.py), the devices of all
hosts form the mesh and every process runs the same program; process 0 writes the outputs.
"""

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P


def mesh_for(n_members, batch_size, devices=None):
  """The ("members", "data") mesh over `devices` (default: all): the largest member-group
  count that divides both the member count and the device count, the remaining factor for
  data, cut to what divides the batch."""
  devices = list(devices if devices is not None else jax.devices())
  n = len(devices)
  members = max(d for d in range(1, n + 1) if n % d == 0 and n_members % d == 0)
  data = n // members
  while batch_size % data:
    data -= 1
  grid = np.asarray(devices[:members * data], dtype=object).reshape(members, data)
  return Mesh(grid, ("members", "data"))


def describe(mesh):
  """What a run records about where it ran."""
  return {"devices": int(mesh.devices.size), "processes": int(jax.process_count()),
          "mesh": {name: int(size) for name, size in mesh.shape.items()},
          "platform": jax.devices()[0].platform}


def member_sharding(mesh):
  """Arrays with a leading member axis: split over "members"."""
  return NamedSharding(mesh, P("members"))


def replicated(mesh):
  return NamedSharding(mesh, P())


def batch_sharding(mesh):
  """A member's (batch, d) arrays: rows split over "data" (None on one data shard)."""
  return NamedSharding(mesh, P("data")) if mesh.shape["data"] > 1 else None


def put(tree, sharding):
  """Places host arrays (the same on every process) as global arrays with `sharding`."""
  def one(x):
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])
  return jax.tree_util.tree_map(one, tree)


def to_host(tree):
  """Global arrays back to NumPy on every process (an all-gather across processes)."""
  if jax.process_count() == 1:
    return jax.device_get(tree)
  return multihost_utils.process_allgather(tree, tiled=True)


def episode_sharding(n_episodes, devices=None):
  """Collection: episodes split over every device (None when there is one, or they do not
  divide)."""
  devices = list(devices if devices is not None else jax.devices())
  if len(devices) == 1 or n_episodes % len(devices):
    return None
  return NamedSharding(Mesh(np.asarray(devices, dtype=object), ("episodes",)), P("episodes"))
