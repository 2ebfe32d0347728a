"""Run a small ensemble on one device and sharded over two; print a JSON verdict.

Run by tests/test_sharding.py in a fresh interpreter, because the number of CPU devices
(``XLA_FLAGS=--xla_force_host_platform_device_count=2``) is fixed when jax starts.
"""

import json
import sys

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxgran as jg  # noqa: E402
from jaxgran.protocol import ahead, drive  # noqa: E402
from jaxgran.pytrees import replace  # noqa: E402
from jaxgran.protocol.ensemble import prepare_ensemble  # noqa: E402
from jaxgran.relax import relax_batch  # noqa: E402
from jaxgran.sharding import ensemble_mesh, shard_ensemble  # noqa: E402

MEMBERS, N, STEPS = 4, 60, 600


def main():
    model = jg.ContactModel()
    params = jg.contact_params(k_n=1e4, k_t=1e4 * 2 / 7, gamma_n=20.0, gamma_t=10.0, mu=0.3, mu_wall=0.3)
    packings = [jg.random_packing(N, phi=0.8, seed=s) for s in range(MEMBERS)]
    pair_fns, system, state = prepare_ensemble(model, params, packings)
    rng = np.random.default_rng(1)
    state = replace(state, velocity=jnp.asarray(rng.normal(size=state.velocity.shape)))
    dt = 0.05 * jg.critical_time_step(model, params, jg.make_particles(packings[0].radius), 0.05)

    @jax.jit
    def md(system, state):
        def body(s, _):
            return jg.verlet_step_batch(model, pair_fns, system, s, dt)[0], None
        return jax.lax.scan(body, state, None, length=STEPS)[0]

    bound = jg.critical_time_step(model, params, jg.make_particles(packings[0].radius), 0.05)
    config = jg.FireConfig(dt_start=0.05 * bound, dt_max=0.3 * bound)
    relax = jax.jit(lambda sy, st: relax_batch(model, pair_fns, config, sy, st))

    one = (md(system, state), relax(system, state))
    mesh = ensemble_mesh()
    sharded_system, sharded_state = shard_ensemble((system, state), mesh)
    two = (md(sharded_system, sharded_state), relax(sharded_system, sharded_state))
    placed = {str(d) for d in two[0].position.sharding.device_set}
    paths = [jax.tree_util.keystr(k) for k, _ in jax.tree_util.tree_flatten_with_path(one)[0]]
    leaves_one = jax.tree_util.tree_leaves(one)
    leaves_two = jax.tree_util.tree_leaves(two)
    differing = [k for k, (a, b) in enumerate(zip(leaves_one, leaves_two))
                 if not np.array_equal(np.asarray(a), np.asarray(b))]
    # The training runner with [run].devices = 0 (both devices) against 1. As one batch
    # (not the CPU's way: drive.IN_TURN_PLATFORMS emptied), in short chunks so that the
    # batch shrinks as members finish (on two devices: one per device), on one device and
    # on two; then on two with the members in turn through each chunk, the CPU's way.
    cfg = jg.Config.from_dict(dict(
        run=dict(name="sharded", members=4, seed=0), packing=dict(n=64, phi=0.75),
        protocol=dict(p_max=2.0, strain_step=1e-3, n_cycles=1),
        output=dict(snapshots=False, figures=False)))
    widths, running_batch, in_turn = [], drive.running_batch, drive.IN_TURN_PLATFORMS
    ahead.SHRINK_MIN_DISKS = 0  # these small members shrink too (the mechanism under test)

    def recorded(*args):
        keep = running_batch(*args)
        widths[-1].add(MEMBERS if keep is None else len(keep))
        return keep

    drive.running_batch = recorded
    runs = []
    for platforms, d in (((), 1), ((), 0), (in_turn, 0)):
        drive.IN_TURN_PLATFORMS = platforms
        widths.append(set())
        runs.append(jg.run(cfg.replace(run={"devices": d}), None, progress=False,
                           chunk_iterations=200))
    # Lists with no head-room at a loose start overflow as the members are compressed:
    # the regrown lists on two devices (as a shrinking batch, and in turn) against one.
    import dataclasses

    from jaxgran.protocol import LoadingProtocol, run_cycles

    loose = [jg.random_packing(40, phi=0.70, seed=s) for s in range(MEMBERS)]
    law = jg.contact_params(k_n=1e5, k_t=1e5 * 2 / 7, gamma_n=50.0, gamma_t=25.0, mu=0.1,
                            mu_wall=0.0)
    fns, sy, st = prepare_ensemble(model, law, loose)
    fns = dataclasses.replace(fns, capacity_multiplier=1.0, pair_headroom=1.0)
    st = replace(st, pairs=fns.allocate_batch([jnp.asarray(p.position) for p in loose],
                                              radius=[p.radius for p in loose]))
    b = jg.critical_time_step(model, law, loose[0].particles(), 0.01)
    fire = jg.FireConfig(dt_start=0.05 * b, dt_max=0.3 * b, tolerance=jg.Tolerance(
        force_tolerance=1e-6, kinetic_tolerance=1e-12, absolute_force=1e-5,
        energy_floor=1e-14))
    loading = LoadingProtocol(p_max=10.0, strain_step=3e-3, n_cycles=1)
    grown = []
    sharded = shard_ensemble((sy, st), mesh)
    for platforms, placed in (((), (sy, st)), ((), sharded), (in_turn, sharded)):
        drive.IN_TURN_PLATFORMS = platforms
        widths.append(set())
        caps = []
        grown.append(run_cycles(model, fns, fire, loading, *placed, chunk_iterations=200,
                                on_chunk=lambda m, r: caps.append(
                                    m.loop.state.pairs.idx.shape[-1]))[2])
        grown[-1]["capacities"] = caps
    drive.running_batch = running_batch
    # A memory readout (issue 14) spreads its (packing, n) members over the devices too.
    from jaxgran.protocol.readout_run import run_readout

    rcfg = jg.Config.from_dict(dict(
        run=dict(name="sharded-readout", members=1), packing=dict(n=40, phi=0.76),
        protocol=dict(p_max=10.0, strain_step=3e-3, n_cycles=1),
        readout=dict(after_cycles=[0, 1], p_ratio=2.0, step_ratio=0.5)))
    readouts = [run_readout(rcfg.replace(run={"devices": d}), None, progress=False)
                for d in (1, 0)]
    rows = ("phi", "iterations", "contacts", "cycle", "leg", "pressure", "slip", "status")
    print(json.dumps(dict(
        overflow_capacity=[int(st.pairs.idx.shape[-1])] + [max(g["capacities"]) for g in grown],
        overflow_widths=[sorted(w) for w in widths[3:]],
        overflow_differing=[[k for k in ("phi", "pressure", "slip", "iterations", "contacts",
                                         "status", "stress")
                             if not np.array_equal(grown[0][k], g[k])] for g in grown[1:]],
        overflow_stress_difference=max(float(np.max(np.abs(grown[0]["stress"] - g["stress"]))
                                             / np.max(np.abs(grown[0]["stress"])))
                                       for g in grown[1:]),
        readout_devices=[r.header["devices"] for r in readouts],
        readout_differing=[k for k in readouts[0].rows
                           if not np.array_equal(readouts[0].rows[k], readouts[1].rows[k],
                                                 equal_nan=True)],  # made, broken: NaN off the readout leg
        runner_devices=[r.header["devices"] for r in runs],
        runner_widths=[sorted(w) for w in widths[:3]],
        runner_idle=[int(np.sum(r.header["idle_evaluations"])) for r in runs],
        runner_area=[np.asarray(r.table["area"]).ravel().tolist() for r in runs],
        runner_rows_equal=[all(np.array_equal(runs[0].rows[k], r.rows[k]) for k in rows)
                           for r in runs[1:]],
        runner_stress_difference=max(float(np.max(np.abs(runs[0].rows["stress"] - r.rows["stress"]))
                                           / np.max(np.abs(runs[0].rows["stress"])))
                                     for r in runs[1:]),
        runner_differing=[[k for k in runs[0].rows
                           if not np.array_equal(runs[0].rows[k], r.rows[k])] for r in runs[1:]],
        devices=len(jax.devices()), placed_on=len(placed), leaves=len(leaves_one),
        differing=[paths[k] for k in differing],
        relative_difference=[float(np.max(np.abs(np.asarray(leaves_one[k]) - np.asarray(leaves_two[k])))
                                   / np.max(np.abs(np.asarray(leaves_one[k])))) for k in differing], rebuilds=np.asarray(one[0].pairs.rebuilds).tolist(),
        relax_status=np.asarray(one[1].status).tolist(),
        relax_iterations=np.asarray(one[1].iterations).tolist())))


if __name__ == "__main__":
    sys.exit(main())
