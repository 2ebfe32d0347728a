"""``build(config)``: one place that assembles a run from a :class:`~jaxgran.config.Config`.

The runner, the experiments and the benchmarks all call it, so a TOML section is the one
source of every number: the packings, the contact law, the relaxation, the protocol and
its params, the pair lists, and the stacked system and state.
"""

from __future__ import annotations

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from jaxgran.compiler import multi_output_fusion_active
from jaxgran.config import Config
from jaxgran.contact import ContactModel, contact_params
from jaxgran.integrate import critical_time_step
from jaxgran.packing import Packing, bidisperse_radii, polydisperse_radii, random_packings
from jaxgran.particles import make_particles
from jaxgran.protocol.cycle import build_training
from jaxgran.protocol.ensemble import prepare_ensemble
from jaxgran.pytrees import stack
from jaxgran.protocol.perturbation import AcousticPerturbation
from jaxgran.protocol.readout import MemoryReadout, readout_members
from jaxgran.protocol.training import LoadingProtocol
from jaxgran.relax import DampedConfig, FireConfig, Tolerance


@dataclasses.dataclass(frozen=True)
class Run:
    """Everything a training run needs, built from one configuration.

    Attributes:
      config: the configuration.
      packings: the starting configurations (host).
      model, params: the contact law and its leaves.
      relaxation: the ``FireConfig`` or ``DampedConfig``; ``bound`` the Verlet bound it
        was scaled from.
      loading: the ``[protocol]`` section; ``protocol`` and ``protocol_params`` the cyclic
        training on the seam and its stacked leaves.
      pair_fns, system, state: the stacked ensemble.
    """

    config: Config
    packings: list
    model: ContactModel
    params: object
    relaxation: object
    bound: float
    loading: LoadingProtocol
    protocol: object
    protocol_params: object
    pair_fns: object
    system: object
    state: object

    @property
    def dtype(self):
        return dtype_of(self.config)


def dtype_of(config: Config):
    return jnp.float64 if config.run.precision == "float64" else jnp.float32


def build(config: Config, packings: list | None = None, *,
          member_params: list | None = None, bound: float | None = None) -> Run:
    """Assemble the run of ``config`` (``packings``: use these instead of building them).

    ``member_params``: one ``ContactParams`` per packing (from :func:`build_model` of each
    member's configuration) instead of ``[contact]``'s one set; ``Run.params`` is then
    their stack and the time step is sized for the stiffest member (:func:`stiffest_params`).
    The contact law itself (``normal``, ``friction``) is ``config``'s for every member.
    ``bound``: the Verlet bound to scale ``[relax].dt`` from instead of computing it (a
    resumed run keeps the one its header recorded, so that it resumes bit for bit when a
    later jaxgran computes the bound differently).
    """
    if not multi_output_fusion_active():
        warnings.warn("XLA:CPU's multi-output fusions are off in this process (JAX started "
                      "its backend before `import jaxgran`, or XLA_FLAGS sets "
                      "xla_backend_extra_options or xla_cpu_use_fusion_emitters): a "
                      "training run is up to 1.9x slower; import jaxgran before the "
                      "first JAX computation",
                      RuntimeWarning, stacklevel=2)
    packings = build_packings(config) if packings is None else packings
    model, params = build_model(config)
    shared, sizing = params, params
    if member_params is not None:
        params, shared, sizing = stack(member_params), None, stiffest_params(member_params)
        # one static law for the ensemble: frictional walls if any member has them
        model = dataclasses.replace(model, wall_friction=model.friction
                                    and float(sizing.mu_wall) > 0)
    relaxation, bound = build_relaxation(config, model, sizing, packings, bound)
    pair_fns, system, state = prepare_ensemble(model, shared, packings, dtype=dtype_of(config),
                                               skin=config.run.skin,
                                               member_params=member_params)
    loading = config.protocol
    lengths = np.stack([np.asarray(p.hi - p.lo, float) for p in packings])
    protocol, protocol_params = build_protocol(config, lengths, relaxation)
    return Run(config=config, packings=packings, model=model, params=params,
               relaxation=relaxation, bound=bound, loading=loading, protocol=protocol,
               protocol_params=protocol_params, pair_fns=pair_fns, system=system,
               state=state)


def build_packings(config: Config) -> list[Packing]:
    """The starting configurations: random (seeded) or loaded from ``[packing].files``."""
    pk = config.packing
    if pk.files:
        from jaxgran.io.configuration import load_packing

        packings = [load_packing(f) for f in pk.files]
    else:
        seeds = [config.run.seed + k for k in range(config.run.members)]
        packings = random_packings(pk.n, seeds, phi=pk.phi, aspect=pk.aspect,
                                   radius=packing_radii(config))
    # a readout run: one member per packing and n, member k * len(after_cycles) + j
    return readout_members(config.readout, packings) if config.readout.enabled else packings


def packing_radii(config: Config) -> np.ndarray:
    """(n,) radii of the random packings of ``[packing]`` (bidisperse or polydisperse)."""
    pk = config.packing
    if pk.dispersity == "polydisperse":
        return polydisperse_radii(pk.n, pk.diameters)
    return bidisperse_radii(pk.n, pk.size_ratio)


def build_model(config: Config):
    """``(model, params)`` of the ``[contact]`` section in the run's precision."""
    c = config.contact
    lammps = c.convention == "lammps"
    model = ContactModel(normal=c.normal, friction=c.friction,
                         wall_friction=c.friction and c.mu_wall > 0,
                         contact_point="lammps" if lammps else "midpoint",
                         history_update="endpoint" if lammps else "midpoint")
    params = contact_params(k_n=c.k_n, k_t=c.k_t if c.friction else 0.0, gamma_n=c.gamma_n,
                            gamma_t=c.gamma_t if c.friction else 0.0, mu=c.mu,
                            mu_wall=c.mu_wall, reset_ratio=c.reset_ratio,
                            dtype=dtype_of(config))
    return model, params


def stiffest_params(member_params: list):
    """The leaf-wise largest of ``member_params``: its Verlet bound
    (:func:`~jaxgran.integrate.critical_time_step`, which falls as k_n' and k_t' grow) is
    at most every member's, so one time step sized from it is stable for all."""
    return jax.tree_util.tree_map(lambda *leaves: jnp.max(jnp.stack(leaves)), *member_params)


def build_protocol(config: Config, lengths, relaxation):
    """``(protocol, params)`` on the seam (:mod:`jaxgran.protocol.seam`) for members whose
    starting box ``lengths`` are (B, 2): the cyclic training of ``[protocol]``, wrapped in
    the acoustic perturbation when ``[perturbation].from_cycle`` is set (kicks on the MD
    time step of the relaxation, ``relaxation``), or in the memory readout when
    ``[readout].after_cycles`` is."""
    dtype = dtype_of(config)
    protocol, params = build_training(config.protocol, lengths, dtype)
    if config.perturbation.enabled:
        dt = relaxation.dt_max if isinstance(relaxation, FireConfig) else relaxation.dt
        params = AcousticPerturbation.params(config.perturbation, params,
                                             p_max=config.protocol.p_max, dt=dt, dtype=dtype)
        # without friction nothing turns a disk, so a kicked rotation would never relax
        protocol = AcousticPerturbation(protocol, rotation=config.perturbation.rotation
                                        and config.contact.friction)
    if config.readout.enabled:  # members laid out by build_packings
        protocol, params = MemoryReadout.build(config, protocol, params)
    return protocol, params


def build_relaxation(config: Config, model, params, packings, bound: float | None = None):
    """The FIRE or damped-MD configuration and the Verlet bound it was scaled from
    (``bound``: this one instead of :func:`~jaxgran.integrate.critical_time_step`'s)."""
    r, p_max = config.relax, config.protocol.p_max
    particles = make_particles(np.concatenate([q.radius for q in packings]),
                               np.concatenate([q.mass for q in packings]))
    dashpots = r.fire_dashpots or r.method != "fire"
    if bound is None:
        bound = critical_time_step(model, params, particles, r.overlap, dashpots=dashpots)
    # The absolute criteria are on the scale of the loading (a contact force of P_max times
    # a small diameter, its elastic energy ~ that force times the overlap), so that the
    # loose states near P = 0 are judged as strictly as the loaded ones, not infinitely so.
    tolerance = Tolerance(force_tolerance=r.force_tolerance,
                          kinetic_tolerance=r.kinetic_tolerance,
                          absolute_force=r.absolute_force * p_max,
                          energy_floor=r.kinetic_tolerance * p_max * r.overlap,
                          max_steps=r.max_steps)
    dt = r.dt * bound
    if r.method == "fire":
        return FireConfig(dt_start=dt / r.fire_ramp, dt_max=dt, n_delay=r.fire_delay,
                          tolerance=tolerance, dashpots=dashpots), bound
    return DampedConfig(dt=dt, global_damping=r.global_damping, tolerance=tolerance), bound
