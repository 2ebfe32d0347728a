"""Checks of a run's inputs on the host, before anything is compiled, and of its overlaps.

Numpy only. :func:`preflight` is what :func:`jaxgran.runner.run` calls before it builds
anything: the strain step against the box, the overlap the loading implies, and the
pressure of starting packings read from files.
:func:`max_overlap` measures the largest overlap of a configuration from its contact list.

Reduced units: length = small-disk diameter, so the limits below are in diameters.
"""

from __future__ import annotations

import warnings

import numpy as np

from jaxgran.errors import ConfigError, InputError

#: The largest inward move of a wall in one quasi-static step, in small diameters. A wall
#: that jumps a sizeable fraction of a disk per step skips the rearrangements it should
#: trace (issue 15: 0.72 diameters per step gave A_1 100x the converged value).
MAX_WALL_STEP = 0.1
#: The largest strain step measured in docs/accuracy.md (A_n already off by a factor 3 in
#: trained loops there); beyond it the error of a run is unknown.
MEASURED_STRAIN_STEP = 1e-3
#: The largest overlap at P_max, in small diameters, a run may reach without
#: ``[relax].allow_large_overlaps``: the Hertz law and the time step assume small overlaps.
MAX_OVERLAP = 0.05
#: A starting packing whose normal forces every disk's Coulomb caps could balance, up to
#: this fraction of the mean contact force, is (close to) an equilibrium, so its first
#: relaxation keeps its pressure; refused when that is above ``START_MARGIN * p_max``
#: (closer to p_max the relaxation decides).
BALANCED = 1e-2
START_MARGIN = 1.1



def preflight(config, packings=None) -> list[str]:
    """Refuse a run that cannot succeed, before anything is compiled.

    Args:
      config: the run.
      packings: the starting packings when they come from ``[packing].files`` (host);
        None for random packings (their box is known from ``[packing]`` alone).

    Returns:
      The warnings to give once every other check has passed (refusals come first).

    Raises:
      ConfigError: a strain step that moves a wall more than :data:`MAX_WALL_STEP` per
        step; loading that implies overlaps beyond :data:`MAX_OVERLAP`; a packing from a
        file already at or above ``p_max``.
      InputError: packings of different sizes or boxes.
    """
    if packings:
        _same_shape(config, packings)
        lengths = np.stack([np.asarray(p.hi - p.lo, float) for p in packings])
        radius = packings[0].radius
    else:
        from jaxgran.build import packing_radii
        from jaxgran.packing import box_lengths

        radius = packing_radii(config)
        lengths = box_lengths(radius, config.packing.phi, config.packing.aspect)[None]
    notes = [check_strain_step(config, lengths), check_fire_damping(config, radius)]
    check_loading_overlap(config, radius)
    check_float32_tolerance(config, lengths, radius)
    for path, packing in zip(config.packing.files, packings or ()):
        check_start_pressure(config, packing, path)
    return [note for note in notes if note]


def check_strain_step(config, lengths) -> str | None:
    """Refuse a wall move per step, ``strain_step * L / 2``, above :data:`MAX_WALL_STEP`;
    return a warning past :data:`MEASURED_STRAIN_STEP`, else None."""
    pr = config.protocol
    length = float(np.max(np.asarray(lengths, float)[:, pr.axis]))
    move = pr.strain_step * length / 2
    if move > MAX_WALL_STEP:
        raise ConfigError(
            f"[protocol].strain_step = {pr.strain_step!r} moves each wall {move:.3g} small "
            f"diameters per step on this box (L = {length:.4g}); at most {MAX_WALL_STEP} is "
            f"allowed: set strain_step <= {2 * MAX_WALL_STEP / length:.3g}")
    if pr.strain_step > MEASURED_STRAIN_STEP:
        return (f"[protocol].strain_step = {pr.strain_step!r} is beyond the range measured "
                f"in docs/accuracy.md (up to {MEASURED_STRAIN_STEP:g}, where A_n is already "
                f"off by a factor ~3): expect loop areas far from converged")
    return None


#: FIRE under dashpots whose damped Verlet bound is below this fraction of the undamped
#: one is warned about: at 0.35 (gamma' = 2000) it took 25 to 50 times the iterations.
HEAVY_DAMPING = 0.7


def check_fire_damping(config, radius) -> str | None:
    """A warning when FIRE relaxes under heavy contact dashpots (``[relax].fire_dashpots``
    true and the dashpots cut the Verlet bound below :data:`HEAVY_DAMPING` of the undamped
    one), naming the key that makes it fast; else None."""
    r = config.relax
    if r.method != "fire" or not r.fire_dashpots:
        return None
    from jaxgran.build import build_model
    from jaxgran.integrate import critical_time_step
    from jaxgran.particles import make_particles

    model, params = build_model(config)
    particles = make_particles(np.asarray(radius, float))
    damped = critical_time_step(model, params, particles, r.overlap)
    free = critical_time_step(model, params, particles, r.overlap, dashpots=False)
    if damped >= HEAVY_DAMPING * free:
        return None
    return (f"[contact].gamma_n = {config.contact.gamma_n:g}, gamma_t = "
            f"{config.contact.gamma_t:g}: the dashpots cut the stable FIRE step to "
            f"{damped / free:.2f} of the undamped one and slow FIRE many times over "
            f"(docs/performance.md 2b); set [relax].fire_dashpots = false to relax without "
            f"them (the same equilibria, a different path)")


def loading_overlap(config, radius) -> float:
    """The overlap of a contact between two small disks carrying ``p_max`` times a small
    diameter (a typical contact at P_max; the largest are a few times larger)."""
    c = config.contact
    force = config.protocol.p_max * 1.0  # P_max times a small diameter (the unit length)
    r_eff = 0.5 * float(np.min(radius))  # two small disks: the smallest R_eff
    if c.normal == "hooke":
        return force / c.k_n
    return (force / (c.k_n * np.sqrt(r_eff))) ** (2 / 3)  # k_n sqrt(R delta) delta = F


def check_loading_overlap(config, radius) -> None:
    """Refuse loading whose typical overlap at P_max already exceeds :data:`MAX_OVERLAP`."""
    delta = loading_overlap(config, radius)
    if delta > MAX_OVERLAP and not config.relax.allow_large_overlaps:
        raise ConfigError(
            f"[protocol].p_max = {config.protocol.p_max:g} with [contact].k_n = "
            f"{config.contact.k_n:g} gives overlaps of about {delta:.3g} small diameters at "
            f"P_max, beyond {MAX_OVERLAP} where the Hertz law and the time step hold: lower "
            f"p_max or raise k_n (or set [relax].allow_large_overlaps = true)")


def float32_force_floor(config, lengths, radius) -> float:
    """The force balance, relative to the contact force, that float32 positions can reach.

    Positions are absolute coordinates up to the box length L, resolved to about
    ``eps * L`` (eps = 2**-23); a contact of overlap delta changes its force by
    ``(3/2) eps L / delta`` of itself (Hertz; ``eps L / delta`` Hooke) across that
    resolution. Taken at the typical overlap at P_max (:func:`loading_overlap`), where the
    relative criterion is the strictest. Measured (32 disks, L ~ 8, overlaps up to 0.2):
    FIRE reached 9e-6 and ran to max_steps at 1e-6, against an estimate of 1e-5 here.
    """
    eps = float(np.finfo(np.float32).eps)
    length = float(np.max(np.asarray(lengths, float)))
    delta = loading_overlap(config, radius)
    return (1.5 if config.contact.normal == "hertz" else 1.0) * eps * length / delta


def check_float32_tolerance(config, lengths, radius) -> None:
    """Refuse float32 with a ``[relax].force_tolerance`` ten times below
    :func:`float32_force_floor`: every loaded relaxation would run to ``max_steps``."""
    if config.run.precision != "float32":
        return
    floor = float32_force_floor(config, lengths, radius)
    tol = config.relax.force_tolerance
    if tol < 0.1 * floor:
        raise ConfigError(
            f'[relax].force_tolerance = {tol:g} cannot be reached with [run].precision = '
            f'"float32": float32 positions on this box (L = {np.max(lengths):.4g}) leave '
            f"a force imbalance of about {floor:.1g} of the contact force at the overlaps "
            f"of P_max, so every relaxation would run to max_steps; set precision = "
            f'"float64" or force_tolerance >= {floor:.1g}')


def watch_overlaps(config, header: dict, turns, packings) -> ConfigError | None:
    """Measure the largest overlap at each new P_max turning point.

    Records it in ``header["max_overlap_at_p_max"]`` (per member, per cycle); past
    ``[relax].overlap`` (what a Hertz time step was sized for) warns once and adds the
    warning to ``header["warnings"]``; past :data:`MAX_OVERLAP` returns the error to raise
    unless ``[relax].allow_large_overlaps``.

    Args:
      turns: ``(member, cycle, leg, pair keys, positions, lo, hi)`` per turning point.
    """
    from jaxgran.protocol.training import COMPRESS  # the leg that ends at P_max

    found = header.setdefault("max_overlap_at_p_max", [[] for _ in packings])
    error = None
    for k, cycle, leg, keys, x, lo, hi in turns:
        if leg != COMPRESS:
            continue
        overlap = max_overlap(x, packings[k].radius, lo, hi, keys)
        found[k].append(round(overlap, 9))
        # a Hooke contact's bound does not depend on the overlap: nothing to warn of
        if overlap > config.relax.overlap and config.contact.normal != "hooke":
            text = (f"member {k}: the largest overlap at P_max in cycle {cycle} is "
                    f"{overlap:.3g} small diameters, above [relax].overlap = "
                    f"{config.relax.overlap:g} that the time step was sized for: raise "
                    f"[relax].overlap (a smaller time step) or lower [protocol].p_max")
            if not header.get("warnings"):  # once per run; the header keeps the rest
                warnings.warn(text, RuntimeWarning, stacklevel=2)
            kept = header.setdefault("warnings", [])
            if len(kept) < 20:
                kept.append(text)
        if overlap > MAX_OVERLAP and not config.relax.allow_large_overlaps and error is None:
            error = large_overlap_error(overlap, k, cycle)
    return error


def large_overlap_error(overlap: float, member: int, cycle: int) -> ConfigError:
    """The refusal of a run whose measured overlap at P_max exceeds :data:`MAX_OVERLAP`."""
    return ConfigError(
        f"member {member} reached an overlap of {overlap:.3g} small diameters at P_max in "
        f"cycle {cycle}, beyond {MAX_OVERLAP} where the Hertz law and the time step hold "
        f"(finished cycles are saved): lower [protocol].p_max or raise [contact].k_n (or set "
        f"[relax].allow_large_overlaps = true and rerun to resume)")


def max_overlap(position, radius, lo, hi, keys) -> float:
    """Largest overlap (disk–disk over the pairs ``keys = i * N + j``, and disk–wall)."""
    position, radius = np.asarray(position, float), np.asarray(radius, float)
    n = radius.size
    keys = np.asarray(keys, np.int64)
    i, j = keys // n, keys % n
    pairs = radius[i] + radius[j] - np.linalg.norm(position[i] - position[j], axis=-1)
    walls = np.concatenate([radius[:, None] - (position - np.asarray(lo, float)),
                            radius[:, None] - (np.asarray(hi, float) - position)], axis=1)
    return float(max(np.max(pairs, initial=0.0), np.max(walls, initial=0.0)))


def pair_list_overlap(position, radius, lo, hi, idx) -> float:
    """:func:`max_overlap` of one configuration over the pairs of its list ``idx`` (2, C)
    (empty slots hold ``i = N``); NaN for a configuration that is not finite."""
    position, radius = np.asarray(position, float), np.asarray(radius, float)
    if not np.all(np.isfinite(position)):
        return float("nan")
    n = radius.size
    i, j = np.asarray(idx)
    valid = i < n
    return max_overlap(position, radius, lo, hi, i[valid].astype(np.int64) * n + j[valid])


def time_step_error(config, dt: float, bound_at, overlaps, where) -> ConfigError | None:
    """Refuse a time step above the Verlet bound at the overlap a run has reached.

    ``[relax].dt`` is a fraction of the bound at ``[relax].overlap``; a Hertz contact
    stiffens as sqrt(overlap), so the same ``dt`` is unstable once the overlaps outgrow
    ``[relax].overlap / [relax].dt**4`` (issue 15: damped MD sized for 1e-4 at dt = 1 went
    NaN after 183 s and saved nothing). The host measures the overlaps; nothing that is
    computed changes, so a run that passes is bit for bit the run without the check.

    Args:
      dt: the relaxation's (largest) time step.
      bound_at: ``bound_at(overlap)``, the Verlet bound there
        (:func:`jaxgran.engine.time_step_bound`).
      overlaps: (B,) the largest overlap of each member now (NaN: not measured).
      where: ``where(k)``, the message's subject for member ``k``, with its verb
        (``"member 0 in cycle 2 reached"``).

    Returns:
      The error for the first member whose overlap makes ``dt`` exceed the bound, or None.
    """
    r = config.relax
    for k, overlap in enumerate(np.asarray(overlaps, float)):
        if not np.isfinite(overlap) or overlap <= r.overlap:
            continue
        bound = bound_at(float(overlap))
        if dt > bound:
            return ConfigError(
                f"{where(k)} an overlap of {overlap:.3g} small diameters, where the "
                f"time step {dt:.3g} exceeds the Verlet stability bound {bound:.3g} "
                f"([relax].dt = {r.dt:g} of the bound at [relax].overlap = {r.overlap:g}): "
                f"set [relax].overlap >= {_round_up(overlap)} or lower [relax].dt to at "
                f"most {_round_down(r.dt * bound / dt)}")
    return None


def _round_up(value: float) -> str:
    """``value`` rounded up to two significant digits, as text."""
    digits = 1 - int(np.floor(np.log10(value)))
    return f"{np.ceil(value * 10**digits) / 10**digits:g}"


def _round_down(value: float) -> str:
    """``value`` rounded down to two significant digits, as text."""
    digits = 1 - int(np.floor(np.log10(value)))
    return f"{np.floor(value * 10**digits) / 10**digits:g}"


def non_finite_advice(config) -> str:
    """What to change after a NaN in a run of ``config`` (the ``[relax]`` keys)."""
    r = config.relax
    return (f"a time step above the stability bound at the overlaps reached: lower "
            f"[relax].dt (now {r.dt:g}) or raise [relax].overlap (now {r.overlap:g}, the "
            f"overlap the time step is sized for); or a wall step that pushes disks into "
            f"each other: lower [protocol].strain_step")


def check_start_pressure(config, packing, path) -> None:
    """Refuse a packing read from ``path`` that is in equilibrium above ``p_max``.

    Its pressure is computed from the normal forces of the file's overlaps. A packing that
    could not be in equilibrium (see :func:`start_pressure`) is left to its first
    relaxation, which may lower its pressure and is checked after it.
    """
    p, residual = start_pressure(config, packing)
    if p >= START_MARGIN * config.protocol.p_max and residual <= BALANCED:
        raise ConfigError(
            f"{path} starts at P = {p:.4g} >= [protocol].p_max = {config.protocol.p_max:g} "
            f"(its overlaps carry that load in equilibrium): it is already compressed past "
            f"the turning point; raise [protocol].p_max or start from a looser packing")


def start_pressure(config, packing) -> tuple[float, float]:
    """``(P, imbalance)`` of a packing as it is.

    P is the Love–Weber pressure of the normal contact forces of its overlaps under
    ``[contact]``, of the contacts ``[protocol].pressure`` names (disk–disk, or disk–disk
    and disk–wall); tangential forces add nothing to the trace. The
    imbalance is the largest, over disks, of the net normal force beyond what the Coulomb
    caps of the disk's contacts (``mu``, ``mu_wall`` times their normal forces) could
    balance, over the mean contact force: <= 0 for a packing that may be in frictional
    equilibrium, of order 1 for overlaps that the first relaxation will push apart.
    """
    from scipy.spatial import cKDTree

    x, r = np.asarray(packing.position, float), np.asarray(packing.radius, float)
    lo, hi = np.asarray(packing.lo, float), np.asarray(packing.hi, float)
    pairs = cKDTree(x).query_pairs(2 * r.max(), output_type="ndarray")
    i, j = pairs[:, 0], pairs[:, 1]
    branch = x[i] - x[j]
    distance = np.linalg.norm(branch, axis=1)
    delta = r[i] + r[j] - distance
    on = delta > 0
    i, j, branch, distance, delta = i[on], j[on], branch[on], distance[on], delta[on]
    force = _normal_force(config, delta, r[i] * r[j] / (r[i] + r[j]))
    unit = branch / np.maximum(distance, 1e-300)[:, None]
    net, cap = np.zeros_like(x), np.zeros(r.size)
    np.add.at(net, i, force[:, None] * unit)
    np.add.at(net, j, -force[:, None] * unit)
    np.add.at(cap, i, config.contact.mu * force)
    np.add.at(cap, j, config.contact.mu * force)
    stress_trace = float(np.sum(force * distance))
    magnitudes = [force]
    for axis in (0, 1):  # walls: lower (push +), upper (push -)
        for side, gap in ((1.0, x[:, axis] - lo[axis]), (-1.0, hi[axis] - x[:, axis])):
            d = r - gap
            f = np.where(d > 0, _normal_force(config, np.maximum(d, 0), r), 0.0)
            net[:, axis] += side * f
            cap += config.contact.mu_wall * f
            if config.protocol.pressure == "pairs+walls":  # else P is the pairs' alone
                stress_trace += float(np.sum(f * np.where(d > 0, gap, 0.0)))
            magnitudes.append(f[d > 0])
    loads = np.concatenate(magnitudes)
    area = float(np.prod(hi - lo))
    if loads.size == 0:
        return 0.0, 0.0
    mean = float(np.mean(loads))
    excess = np.linalg.norm(net, axis=1) - cap
    return 0.5 * stress_trace / area, float(np.max(excess) / mean)


def start_above_error(config, member: int, pressure: float) -> ConfigError:
    """The refusal of a starting packing that relaxed to ``pressure >= p_max``."""
    p_max = config.protocol.p_max
    where = (f"{config.packing.files[member]} (member {member})" if config.packing.files
             else f"member {member} (seed {config.run.seed + member})")
    fix = ("start from a looser packing" if config.packing.files
           else "lower [packing].phi")
    return ConfigError(f"{where} relaxes to P = {pressure:.4g} >= [protocol].p_max = "
                       f"{p_max:g}: it is already compressed past the turning point; "
                       f"raise [protocol].p_max or {fix}")


def _normal_force(config, delta, r_eff):
    k_n = config.contact.k_n
    return k_n * delta if config.contact.normal == "hooke" else k_n * np.sqrt(r_eff * delta) * delta


def _same_shape(config, packings) -> None:
    first = packings[0]
    for path, p in zip(config.packing.files, packings):
        if p.radius.size != first.radius.size or not np.allclose(p.hi - p.lo,
                                                                 first.hi - first.lo,
                                                                 rtol=0, atol=1e-9):
            raise InputError(
                f"{path} holds {p.radius.size} disks in a box {np.round(p.hi - p.lo, 6).tolist()}"
                f", but {config.packing.files[0]} holds {first.radius.size} in "
                f"{np.round(first.hi - first.lo, 6).tolist()}: the members of [packing].files "
                f"must have the same number of disks and box size")
