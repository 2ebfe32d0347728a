"""Reading a memory back (issue 14, part 2): the readout protocol's pure functions on
synthetic observations, the analysis on synthetic curves with a known change point, and
one small end-to-end run."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgran.protocol.readout import READOUT, MemoryReadout
from jaxgran.protocol.seam import NO_ERROR, Observation
from jaxgran.protocol.training import (COMPRESS, DECOMPRESS, STUCK, CyclicTraining,
                                       LoadingProtocol)
from jaxgran import status as st

LOADING = LoadingProtocol(p_max=1.0, strain_step=0.01, n_cycles=1, p_tolerance=0.02)
L0 = 10.0  # full step 0.05; the toy packing below reaches P = 1 after 20 full steps


def one(tree):
    return jax.tree_util.tree_map(lambda a: a[0], tree)


def toy_pressure(x):
    """A toy elastic packing that jams at a wall displacement x = 0.1 (a protocol clock
    sees only P)."""
    return max(0.0, x - 0.1)


def walk(protocol, params, max_moves=2000):
    """Drive a protocol's pure functions as the in-flight driver does, on the toy
    packing: returns the recorded rows (dicts) and the last state."""
    step = jax.jit(functools.partial(protocol.next_move))
    pstate, displacement = protocol.init(params, 0)
    accepted, rows = 0.0, []
    trial = accepted + float(displacement)
    for _ in range(max_moves):
        obs = Observation(pressure=jnp.asarray(toy_pressure(trial)),
                          phi=jnp.asarray(0.8 + 0.01 * trial),
                          status=jnp.asarray(st.CONVERGED, jnp.int32),
                          iterations=jnp.asarray(10, jnp.int32))
        move, pstate = step(params, pstate, obs)
        assert int(move.error) == NO_ERROR
        if bool(move.accept):
            accepted = trial
        if bool(move.record):
            rows.append(dict(p=float(obs.pressure), cycle=int(move.cycle), leg=int(move.leg),
                             turn=bool(move.turn), landed=bool(move.landed)))
        if bool(move.stop):
            return rows, pstate
        trial = accepted + float(move.displacement)
    raise AssertionError("the protocol never stopped")


def readout_params(n, p_ratio=2.0, step_ratio=1.0):
    training = CyclicTraining.params(LOADING, [L0])
    return one(MemoryReadout.params(training, [n], [p_ratio * LOADING.p_max], step_ratio))


@pytest.mark.parametrize("n", [0, 1, 3])
def test_readout_follows_n_cycles_then_one_leg_to_p_readout(n):
    protocol = MemoryReadout(CyclicTraining.from_loading(LOADING))
    params = readout_params(n)
    rows, pstate = walk(protocol, params)
    legs = np.array([r["leg"] for r in rows])
    cycles = np.array([r["cycle"] for r in rows])
    reading = legs == READOUT
    first = int(np.flatnonzero(reading)[0])
    # n training cycles first (none for the control), then only readout rows
    assert np.all(reading[first:]) and not np.any(reading[:first])
    assert first == 1 if n == 0 else first > 1
    assert set(cycles[1:first].tolist()) == set(range(n))
    assert np.all(cycles[reading] == n)
    # it trained to P_1 = 1 in each cycle and never beyond p_max (1 + p_tolerance)
    assert sum(r["landed"] for r in rows[:first]) == n
    assert max([r["p"] for r in rows[:first]] + [0.0]) <= 1.02
    # the readout rises past P_1 and stops on the row that landed at p_readout = 2
    p = np.array([r["p"] for r in rows])
    assert rows[-1]["landed"] and 2.0 <= p[-1] <= 2.04
    assert sum(r["landed"] for r in rows[first:]) == 1
    assert np.all(np.diff(p[first:]) >= 0)
    # the state it starts from and every readout step are turning points (contact counts)
    assert rows[first - 1]["turn"] and all(r["turn"] for r in rows[first:])
    assert bool(pstate.done) and not bool(protocol.active(params, pstate))


def test_step_ratio_refines_the_readout_leg_only():
    protocol = MemoryReadout(CyclicTraining.from_loading(LOADING))
    coarse, _ = walk(protocol, readout_params(1))
    fine, _ = walk(protocol, readout_params(1, step_ratio=0.25))
    loaded = lambda rows, leg: sum(r["leg"] == leg and r["p"] > 0.1 for r in rows)  # noqa
    assert loaded(fine, COMPRESS) == loaded(coarse, COMPRESS)
    assert 3.5 < loaded(fine, READOUT) / loaded(coarse, READOUT) < 4.5


def test_training_part_is_the_cyclic_training():
    """Composition, not a copy: the rows before the readout are those of CyclicTraining
    for n cycles."""
    n = 2
    rows, _ = walk(MemoryReadout(CyclicTraining.from_loading(LOADING)), readout_params(n))
    alone = CyclicTraining.from_loading(LOADING)
    loading = LoadingProtocol(**{**LOADING.__dict__, "n_cycles": n})
    reference, _ = walk(alone, one(CyclicTraining.params(loading, [L0])))
    trained = [r for r in rows if r["leg"] != READOUT]
    assert [(r["p"], r["cycle"], r["leg"], r["landed"]) for r in trained] == [
        (r["p"], r["cycle"], r["leg"], r["landed"]) for r in reference]
    assert reference[-1]["leg"] == DECOMPRESS and trained[0]["leg"] == COMPRESS


def test_readout_leg_keeps_loose_thresholds_at_the_training_pressures():
    params = readout_params(1, p_ratio=2.5)
    leg = MemoryReadout.leg_params(params)
    t = params.training
    assert float(leg.p_max) == pytest.approx(2.5)
    assert float(leg.p_zero * leg.p_max) == pytest.approx(float(t.p_zero * t.p_max))
    assert float(leg.loose_ceiling * leg.p_max) == pytest.approx(
        float(t.loose_ceiling * t.p_max))


def test_stuck_readout_names_the_readout_pressure():
    """A readout leg that never reaches p_readout stops with the training's STUCK error,
    whose message names p_readout as the turning pressure."""
    loading = LoadingProtocol(**{**LOADING.__dict__, "max_steps_per_leg": 20})
    protocol = MemoryReadout(CyclicTraining.from_loading(loading))
    params = one(MemoryReadout.params(CyclicTraining.params(loading, [L0]), [0], [2.0]))
    pstate, _ = protocol.init(params, 0)
    flat = Observation(pressure=jnp.asarray(0.5), phi=jnp.asarray(0.8),
                       status=jnp.asarray(st.CONVERGED, jnp.int32),
                       iterations=jnp.asarray(1, jnp.int32))
    move, pstate = protocol.next_move(params, pstate, flat)
    assert bool(pstate.reading) and not bool(move.stop)
    for _ in range(20):
        move, pstate = protocol.next_move(params, pstate, flat)
        if int(move.error):
            break
    assert int(move.error) == STUCK
    message = str(protocol.error(STUCK, 0, params, pstate, flat))
    assert "p_max = 2" in message and "member 0" in message


# -- analysis on synthetic readout legs ---------------------------------------------------

def synthetic_rows(p_change, members=4, below=0.02, above=0.3, seed=0, steps=150):
    """Rows of ``members`` readout legs from P = 0 to 2 whose slip energy and contact
    changes per unit P jump from ``below`` to ``above`` at ``p_change`` (with noise and a
    few pressure drops, as at rearrangements)."""
    from jaxgran.protocol.readout import READOUT

    rng = np.random.default_rng(seed)
    parts = []
    for m in range(members):
        p = np.linspace(0.0, 2.0, steps + 1)
        p[1:] += rng.normal(0, 0.004, steps)
        drops = rng.integers(10, steps, 5)
        p[drops] -= 0.02  # rearrangements: P falls, then rises again
        p_hat = np.maximum.accumulate(p)
        rate = np.where(p_hat > p_change, above, below)
        increments = np.diff(p_hat, prepend=0.0) * rate * rng.uniform(0.5, 1.5, steps + 1)
        increments[drops] += 0.5 * above * 0.02
        slip = np.cumsum(increments) * 256
        made = np.round(increments * 256 * 10)
        parts.append(dict(member=np.full(steps + 2, m), leg=np.r_[1, np.full(steps + 1, READOUT)],
                          pressure=np.r_[0.0, p], phi=np.r_[0.8, 0.8 + 0.01 * p_hat],
                          slip=np.r_[0.0, slip], made=np.r_[np.nan, made],
                          broken=np.r_[np.nan, made], contacts=np.full(steps + 2, 600)))
    return {k: np.concatenate([part[k] for part in parts]) for k in parts[0]}


@pytest.mark.parametrize("p_change", [0.7, 1.0, 1.3])
def test_change_point_finds_a_known_kink(p_change):
    from jaxgran.analysis.readout import change_point, readout_legs

    legs = readout_legs(synthetic_rows(p_change), n_disks=256)
    assert len(legs) == 4 and legs[0]["slip"][0] == 0 and legs[0]["changes"][0] == 0
    for key in ("slip", "changes"):
        fit = change_point(legs, key, 1.0, n_boot=30)
        assert abs(fit["p_star"] - p_change) < 0.06, fit
        assert fit["slope_above"] > 5 * fit["slope_below"]
        assert 0 < fit["p_star_err"] < 0.1
    ratio = change_point(legs, "slip", 1.0, n_boot=0)["ratio"]
    if p_change == 1.0:  # the model-free ratio across P_1: the jump of the rates, 15
        assert 8 < ratio < 25
    else:  # a kink away from P_1 splits one window: smaller
        assert 1 < ratio < 8


def test_no_memory_gives_ratio_one():
    from jaxgran.analysis.readout import binned_rates, change_point, readout_legs

    legs = readout_legs(synthetic_rows(5.0, below=0.1), n_disks=256)
    fit = change_point(legs, "slip", 1.0, n_boot=30)
    assert 0.7 < fit["ratio"] < 1.4
    rates = binned_rates(legs, np.linspace(0, 2, 9))
    assert np.all(np.abs(rates["slip_rate"][1:] / 0.1 - 1) < 0.3)
    assert np.allclose(rates["stiffness"][1:], 100, rtol=0.05)  # phi = 0.8 + 0.01 p_hat


# -- end to end ---------------------------------------------------------------------------

SMALL = {"run": {"members": 1, "name": "readout-test"}, "packing": {"n": 40, "phi": 0.76},
         "protocol": {"p_max": 10.0, "strain_step": 3e-3, "n_cycles": 1},
         "readout": {"after_cycles": [0, 1], "p_ratio": 2.0, "step_ratio": 0.5}}


@pytest.fixture(scope="module")
def small_readout(tmp_path_factory):
    from jaxgran.config import Config
    from jaxgran.protocol.readout_run import run_readout

    config = Config.from_dict(SMALL)
    out = tmp_path_factory.mktemp("readout")
    return config, run_readout(config, out, progress=False), out


@pytest.mark.integration
def test_small_readout_run(small_readout):
    from jaxgran.results import Results

    config, results, out = small_readout
    rows, info = results.rows, results.header["readout"]
    assert info["member_n"] == [0, 1] and info["p_readout"] == 20.0
    assert np.all(rows["status"] == st.CONVERGED)
    for m, n in enumerate(info["member_n"]):
        sel = rows["member"] == m
        leg, p = rows["leg"][sel], rows["pressure"][sel]
        reading = np.flatnonzero(leg == READOUT)
        assert reading[0] == (1 if n == 0 else reading[0]) and np.all(np.diff(reading) == 1)
        assert reading[-1] == sel.sum() - 1  # nothing after the readout
        assert rows["landed"][sel][-1] and 20.0 <= p[-1] <= 20.0 * 1.02
        assert np.sum(rows["landed"][sel]) == n + 1
        # the contacts made and broken at every step account for the change in number
        made, broken = rows["made"][sel][reading], rows["broken"][sel][reading]
        contacts = rows["contacts"][sel]
        np.testing.assert_array_equal(made - broken, contacts[reading] - contacts[reading - 1])
        assert np.all(np.isnan(rows["made"][sel][leg != READOUT]))
    # the training part is an ordinary training run of the same packing
    from jaxgran.build import build
    from jaxgran.protocol import run_cycles

    r = build(config.replace(readout={"after_cycles": []}))  # packing 0, trained alone
    _, _, alone = run_cycles(r.model, r.pair_fns, r.relaxation, config.protocol, r.system,
                             r.state)
    trained = (rows["member"] == 1) & (rows["leg"] != READOUT)
    assert trained.sum() == alone["pressure"].size
    np.testing.assert_allclose(rows["pressure"][trained], alone["pressure"], rtol=1e-5,
                               atol=1e-9)
    # the readout keeps its turning-point contacts: the trained member's two training
    # turns and both members' contacts at P_2; and it reads back from its file
    back = Results.load(out)
    assert [[(c, l) for c, l, _ in keys] for keys in back.contact_keys] == [
        [(1, READOUT)], [(1, COMPRESS), (1, DECOMPRESS), (2, READOUT)]]  # cycles from 1
    assert back.header["readout"] == results.header["readout"]
    np.testing.assert_array_equal(back.rows["made"], rows["made"])


@pytest.mark.integration
def test_small_readout_figures_and_table(small_readout, tmp_path, capsys):
    from jaxgran.analysis.readout import format_readout, readout_summary
    from jaxgran.plots import plot

    _, results, _ = small_readout
    summary = readout_summary(results, n_boot=0)
    assert [g["n"] for g in summary["groups"]] == [0, 1]
    text = format_readout(summary)
    lines = text.splitlines()
    assert lines[3].split()[:2] == ["0", "1"] and lines[4].split()[:2] == ["1", "1"]
    assert lines[3].split()[-2:] == ["-", "-"]  # the control against itself: nothing
    from jaxgran.cli import main

    _, _, out = small_readout
    assert main(["analyze", str(out), "--bootstrap", "0"]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed[3].split()[:2] == ["0", "1"] and printed[4].split()[:2] == ["1", "1"]
    figures = plot(results, tmp_path)
    assert set(figures) == {"readout_rates", "readout_memory"}
    assert "zero_pressure_memory" in figures.skipped  # no member trained twice
    assert (tmp_path / "readout_rates.png").stat().st_size > 10_000


def test_readout_config_errors_name_the_key():
    from jaxgran.config import Config
    from jaxgran.errors import ConfigError

    for table, key in (({"after_cycles": [1, -1]}, "after_cycles"),
                       ({"after_cycles": [3, 3]}, "after_cycles"),
                       ({"p_ratio": 1.0}, "p_ratio"), ({"step_ratio": 0.0}, "step_ratio"),
                       ({"after_cycle": [1]}, "after_cycle")):
        with pytest.raises(ConfigError, match=rf"\[readout\]\.{key}"):
            Config.from_dict({"readout": table})
    assert not Config().readout.enabled
    assert Config.from_dict({"readout": {"after_cycles": [0, 2]}}).readout.enabled


def test_build_lays_out_packings_times_n():
    from jaxgran.build import build_packings, build_protocol
    from jaxgran.config import Config
    from jaxgran.errors import ConfigError

    config = Config.from_dict({"run": {"members": 2}, "packing": {"n": 16},
                               "readout": {"after_cycles": [0, 3, 1], "p_ratio": 1.5}})
    packings = build_packings(config)
    assert [p.seed for p in packings] == [0, 0, 0, 1, 1, 1]
    lengths = np.stack([p.hi - p.lo for p in packings])
    protocol, params = build_protocol(config, lengths, None)
    assert isinstance(protocol, MemoryReadout)
    assert params.training.n_cycles.tolist() == [0, 3, 1, 0, 3, 1]
    np.testing.assert_allclose(params.p_readout, 1.5 * config.protocol.p_max)
    both = config.replace(perturbation={"from_cycle": 1})
    with pytest.raises(ConfigError, match=r"\[readout\] and \[perturbation\]"):
        MemoryReadout.build(both, CyclicTraining(), params.training)


def test_rates_over_the_control_show_a_suppression_below_p1_only():
    from jaxgran.analysis.readout import readout_legs, relative_to_control

    control = readout_legs(synthetic_rows(5.0, below=0.1, seed=1), n_disks=256)
    trained = readout_legs(synthetic_rows(1.0, below=0.04, above=0.1, seed=2), n_disks=256)
    q = relative_to_control(trained, control, "slip", 1.0)
    assert q["windows"] == [[0.5, 1.0], [1.0, 1.5]]
    assert abs(q["mean"][0] - 0.4) < 0.1 and abs(q["mean"][1] - 1.0) < 0.2
    assert all(0 < e < 0.1 for e in q["sem"])


def test_zero_pressure_memory_from_turning_points():
    """Three cycles of one member whose network at P_max changes by 2 of 5 contacts, then
    not at all, while at P ~ 0 it changes completely: the statistics say so."""
    from jaxgran.analysis.readout import zero_pressure_memory

    rows = {k: [] for k in ("member", "cycle", "leg", "pressure", "phi", "landed", "slip")}

    def add(cycle, leg, p, phi, landed=False):
        for k, v in zip(rows, (0, cycle, leg, p, phi, landed, 0.0)):
            rows[k].append(v)

    add(1, COMPRESS, 0.0, 0.80)  # the start carries cycle 1 (cycles count from 1)
    phi_max = [0.850, 0.851, 0.8515]
    for c in range(3):
        add(c + 1, COMPRESS, 0.5, phi_max[c] - 0.01)
        add(c + 1, COMPRESS, 1.0, phi_max[c], landed=True)
        add(c + 1, DECOMPRESS, 0.0, phi_max[c] - 0.02)
    rows = {k: np.asarray(v) for k, v in rows.items()}
    pmax = [np.array([1, 2, 3, 4]), np.array([1, 2, 3, 5]), np.array([1, 2, 3, 5])]
    zero = [np.array([10, 11]), np.array([12]), np.array([13, 14])]
    keys = [[item for c in range(3)
             for item in ((c + 1, COMPRESS, pmax[c]), (c + 1, DECOMPRESS, zero[c]))]]
    out = zero_pressure_memory(rows, keys, [0], p_max=1.0)
    assert out["n"].tolist() == [2, 3]
    np.testing.assert_allclose(out["network_change"], [0.4, 0.0])
    np.testing.assert_allclose(out["network_change_zero"], [1.0, 1.0])
    np.testing.assert_allclose(out["delta_phi"], [0.001, 0.0005], atol=1e-12)
