"""Love–Weber stress, pressure and packing fraction.

    sigma_ab = (1/V) sum_contacts l^a F^b

over disk–disk contacts (l = r_ij, F = force on i from j) and disk–wall contacts (l from the
contact point on the wall to the disk centre, F = force of the wall on the disk). The sign
convention is the granular one: compression is positive. V is the area between the walls.

The seed writes ``sum_{j != i} r_ij F_ij / 2`` over ordered pairs, which is the same sum
over unordered contacts. At mechanical equilibrium this bulk stress equals the boundary
stress: sigma_xx = (force on the x walls) / L_y and sigma_yy = (force on the y walls) / L_x.

Pressure: ``pressure`` is the 2D mean normal stress P = (sigma_xx + sigma_yy) / 2. The seed
calls "the trace of the stress tensor" the pressure; :func:`stress_trace` is the plain trace
sigma_xx + sigma_yy = 2 P. Results files carry both, named.

Which contacts: the seed's stress is "all the binary contact forces and the vectors
connecting the centers of mass", the disk–disk contacts alone (``"pairs"``, the default of
``[protocol].pressure``). ``"pairs+walls"`` adds the disk–wall contacts; at mechanical
equilibrium that sum equals the boundary stress from the wall loads (what LAMMPS's
wall forces give), while the pair-only stress is a few per cent lower (about 0.935 of it
at P_max for 256 disks: the disks next to a wall carry part of the load to it directly).
See docs/physics.md.
"""

from __future__ import annotations

import jax.numpy as jnp


def love_weber_stress(branch, force, mask, area) -> jnp.ndarray:
    """(2, 2) stress from per-contact branch vectors and forces.

    Args:
      branch: (..., 2) branch vectors l.
      force: (..., 2) contact forces F acting on the disk at the head of l.
      mask: (...) bool, contacts to include.
      area: the 2D volume V.
    """
    weighted = jnp.where(mask[..., None], force, 0.0)
    flat_l = branch.reshape(-1, 2)
    flat_f = weighted.reshape(-1, 2)
    # A reduction, not einsum: a dot_general's blocking (and so its rounding) depends on
    # the batch size and the device count; this sum's order does not.
    return jnp.sum(flat_l[:, :, None] * flat_f[:, None, :], axis=0) / area


#: The pressure definitions of ``[protocol].pressure``.
PRESSURE_DEFINITIONS = ("pairs", "pairs+walls")


def observed_stress(forces, definition: str = "pairs") -> jnp.ndarray:
    """The (2, 2) stress of a force evaluation a protocol observes: the disk–disk stress
    (``"pairs"``, the seed's) or the whole Love–Weber stress (``"pairs+walls"``)."""
    if definition == "pairs":
        return forces.pair_stress
    if definition == "pairs+walls":
        return forces.stress
    raise ValueError(f"unknown pressure definition {definition!r}; use one of "
                     f"{PRESSURE_DEFINITIONS}")


def observed_pressure(forces, definition: str = "pairs") -> jnp.ndarray:
    """The pressure of :func:`observed_stress` (linear in the forces, as its tangent)."""
    return pressure(observed_stress(forces, definition))


def pressure(stress) -> jnp.ndarray:
    """Mean normal stress (sigma_xx + sigma_yy) / 2 in 2D."""
    return 0.5 * (stress[..., 0, 0] + stress[..., 1, 1])


def stress_trace(stress) -> jnp.ndarray:
    """Trace sigma_xx + sigma_yy (the seed's word "trace")."""
    return stress[..., 0, 0] + stress[..., 1, 1]


def packing_fraction(radius, walls) -> jnp.ndarray:
    """Phi = sum of disk areas / area between the four walls."""
    return jnp.pi * jnp.sum(radius**2) / walls.area


def wall_pressure(wall_force, walls) -> jnp.ndarray:
    """(2,) boundary stress along x and y from the forces the disks exert on the walls.

    Each is the mean of the two opposing walls' normal loads divided by the wall length.
    """
    # Disks push the lower walls towards -x / -y and the upper walls towards +x / +y.
    lengths = walls.lengths
    load_x = 0.5 * (wall_force[1, 0] - wall_force[0, 0])
    load_y = 0.5 * (wall_force[3, 1] - wall_force[2, 1])
    return jnp.stack([load_x / lengths[1], load_y / lengths[0]])
