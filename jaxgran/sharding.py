"""Spread an ensemble over devices with ``jax.sharding`` (one mesh axis, ``"ensemble"``).

An ensemble is a stacked pytree whose every array leaf has the members on axis 0
(:func:`jaxgran.protocol.ensemble.prepare_ensemble`). Placing those leaves with
``NamedSharding(mesh, P("ensemble"))`` is all it takes: every jitted function of jaxgran
(``verlet_step_batch``, ``relax_batch``, the quasi-static step) then runs each
device's members on that device, and XLA inserts the one cross-device reduction the batch
needs (the batch-wide rebuild decision, and FIRE's "all members converged" test). There is
no scheduler of our own.

* One host, several GPUs: ``shard_ensemble(tree, ensemble_mesh())``.
* CPU cores as devices: ``XLA_FLAGS=--xla_force_host_platform_device_count=2`` set before
  jax is imported gives two CPU devices (the test suite checks that two devices give
  bit-identical results to one).
* Several hosts: call ``jax.distributed.initialize()`` on every process first;
  ``jax.devices()`` then lists the devices of all hosts and the same mesh spans them.

A member never crosses a device, so a member's trajectory is the one it has alone.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "ensemble"


def ensemble_mesh(devices=None) -> Mesh:
    """A one-axis mesh named ``"ensemble"`` over ``devices`` (default: all devices)."""
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("ensemble_mesh needs at least one device")
    return Mesh(np.array(devices), (AXIS,))


def usable_devices(members: int, devices=None) -> list:
    """The largest prefix of ``devices`` whose length divides ``members``."""
    devices = list(jax.devices() if devices is None else devices)
    count = len(devices)
    while count > 1 and members % count:
        count -= 1
    return devices[:count]


def run_devices(members: int, requested: int, recorded: int | None = None,
                devices=None) -> tuple[list, str | None]:
    """The devices a training run spreads its members over (``[run].devices``).

    Args:
      members: the ensemble's size.
      requested: ``[run].devices``: 1 one device, 0 as many of ``devices`` as divide
        ``members``, k at most the first k.
      recorded: the count a resumed run started with (its header's ``devices``). A resume
        keeps it, whatever ``requested`` says, so that it goes on bit for bit: the roundings
        of a sharded batch differ from those of one device.
      devices: default ``jax.devices()``.

    Returns:
      ``(devices, note)``: ``note`` says why a resume could not keep ``recorded`` (this
      process has fewer devices), else None.
    """
    available = list(jax.devices() if devices is None else devices)
    if recorded is not None:
        if recorded <= len(available) and members % recorded == 0:
            return available[:recorded], None
        chosen, _ = run_devices(members, requested, None, available)
        return chosen, (f"this run started on {recorded} devices and resumes on "
                        f"{len(chosen)} (this process has {len(available)}): its roundings "
                        f"from here on differ from an uninterrupted run's; on CPU, set "
                        f"XLA_FLAGS=--xla_force_host_platform_device_count={recorded} "
                        f"before JAX starts (the jaxgran command does) to keep them")
    if requested == 1:
        return available[:1], None
    return usable_devices(members, available[:requested] if requested else available), None


def shard_ensemble(tree, mesh: Mesh):
    """Place every array leaf of a stacked ensemble with its axis 0 split over ``mesh``.

    Args:
      tree: a pytree whose array leaves all have the members on axis 0.
      mesh: from :func:`ensemble_mesh`.

    Returns:
      The same tree with its leaves on the mesh's devices.

    Raises:
      ValueError: the number of members is not a multiple of the number of devices (say
        which numbers would work), or a leaf has no member axis.
    """
    size = mesh.shape[AXIS]
    leaves = [x for x in jax.tree_util.tree_leaves(tree) if hasattr(x, "shape")]
    members = {x.shape[0] if x.ndim else None for x in leaves}
    if None in members or len(members) != 1:
        raise ValueError("shard_ensemble needs a stacked ensemble: every array leaf with "
                         f"the members on axis 0 (leading sizes seen: {sorted(map(str, members))})")
    (count,) = members
    if count % size:
        raise ValueError(f"{count} members cannot be split evenly over {size} devices: use a "
                         f"multiple of {size} members, or {len(usable_devices(count, range(size)))} "
                         "devices (jaxgran.sharding.usable_devices)")
    sharding = NamedSharding(mesh, PartitionSpec(AXIS))
    return jax.tree_util.tree_map(lambda x: _put(x, sharding), tree)


def per_device(fn, mesh: Mesh):
    """``fn`` (stacked ensembles in, stacked ensembles out, every leaf with the members on
    axis 0) run by each device of ``mesh`` on its own members (``shard_map``), with no
    cross-device communication: what ``fn`` decides for its batch (a rebuild, a
    ``lax.map`` over its members) is each device's own."""
    spec = PartitionSpec(mesh.axis_names)
    return jax.shard_map(fn, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)


def _put(x, sharding):
    """``x`` split over ``sharding``'s devices. An array on one device goes through host
    memory: ``device_put`` would slice it with one compiled program per leaf shape (a cold
    10 x 256 run compiled 23 of them). Weakly typed arrays keep that path (and their weak
    type)."""
    if not hasattr(x, "shape"):
        return x
    if (isinstance(x, jax.Array) and not x.weak_type and len(x.sharding.device_set) == 1
            and len(sharding.device_set) > 1):
        x = np.asarray(x)
    return jax.device_put(x, sharding)
