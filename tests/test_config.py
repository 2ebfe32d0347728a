"""Configuration: TOML in, validated sections out, errors that name the key."""

import pathlib
import re

import pytest

from jaxgran.config import Config, ConfigError

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_defaults_round_trip_through_dict():
    cfg = Config()
    again = Config.from_dict(cfg.to_dict())
    assert again == cfg
    assert again.to_dict()["protocol"]["p_max"] == cfg.protocol.p_max


def test_toml_values_are_read(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('[run]\nmembers = 3\n[contact]\nmu = 0.3\nk_n = 20000\n'
                    '[protocol]\nn_cycles = 7\n')
    cfg = Config.from_toml(path)
    assert (cfg.run.members, cfg.contact.mu, cfg.protocol.n_cycles) == (3, 0.3, 7)
    assert isinstance(cfg.contact.k_n, float) and cfg.contact.k_n == 2e4
    assert cfg.source == str(path)


@pytest.mark.parametrize("text, named", [
    ("[contact]\nmuu = 0.3\n", r"\[contact\]\.muu.*did you mean 'mu'"),
    ("[protokol]\np_max = 1\n", r"unknown section \[protokol\].*did you mean 'protocol'"),
    ("[contact]\nmu = -0.1\n", r"\[contact\]\.mu = -0\.1"),
    ("[protocol]\nstrain_step = 0.5\n", r"\[protocol\]\.strain_step"),
    ("[protocol]\nn_cycles = 0\n", r"\[protocol\]\.n_cycles"),
    ("[run]\nprecision = \"float16\"\n", r"\[run\]\.precision"),
    ("[relax]\nmethod = \"newton\"\n", r"\[relax\]\.method"),
    ("[packing]\nphi = 0.9\n", r"\[packing\]\.phi.*loose"),
    ("[protocol]\naffine = 1\n", r"\[protocol\]\.affine.*true or false"),
    ("[contact]\nreset_ratio = 1.5\n", r"\[contact\]\.reset_ratio"),
    ("[contact]\nconvention = \"LAMMPS\"\n", r"\[contact\]\.convention.*\"lammps\""),
    ("[relax]\nfire_delay = 2.5\n", r"\[relax\]\.fire_delay.*integer"),
    ("[relax]\nfire_ramp = 0.5\n", r"\[relax\]\.fire_ramp.*>= 1"),
    ("[relax]\nfire_dashpots = 0\n", r"\[relax\]\.fire_dashpots.*true or false"),
    ("[relax]\nmethod = \"damped\"\nfire_dashpots = false\n",
     r"\[relax\]\.fire_dashpots.*\"fire\" only"),
    ("[run]\nmembers = 2.5\n", r"\[run\]\.members"),
])
def test_bad_input_is_an_error_naming_the_key(tmp_path, text, named):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=named):
        Config.from_toml(path)


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        Config.from_toml(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[run\nmembers = 2\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        Config.from_toml(bad)


def test_the_contact_convention_reaches_the_model():
    from jaxgran.build import build_model

    seed, _ = build_model(Config())
    lammps, _ = build_model(Config().replace(contact={"convention": "lammps"}))
    assert (seed.contact_point, seed.history_update) == ("midpoint", "midpoint")
    assert (lammps.contact_point, lammps.history_update) == ("lammps", "endpoint")
    assert (lammps.normal, lammps.friction) == (seed.normal, seed.friction)


def test_the_fire_constants_reach_the_relaxation():
    import jaxgran as jg
    from jaxgran.build import build_model, build_relaxation

    packings = [jg.random_packing(16, phi=0.7, seed=0)]
    for relax in ({}, {"fire_delay": 5, "fire_ramp": 1.0}):
        config = Config().replace(relax=relax)
        model, params = build_model(config)
        fire, _ = build_relaxation(config, model, params, packings)
        assert fire.n_delay == config.relax.fire_delay
        assert fire.dt_start == fire.dt_max / config.relax.fire_ramp


def test_fire_without_dashpots_is_sized_from_the_undamped_bound():
    """[relax].fire_dashpots = false reaches FireConfig, and its dt is the fraction
    [relax].dt of the undamped bound; with them, of the (smaller) damped one. A resumed
    run's recorded bound replaces the computed one."""
    import jaxgran as jg
    from jaxgran.build import build_model, build_relaxation

    packings = [jg.random_packing(16, phi=0.7, seed=0)]
    config = Config().replace(contact={"gamma_n": 2000.0, "gamma_t": 2000.0})
    model, params = build_model(config)
    particles = packings[0].particles()
    damped, bound = build_relaxation(config, model, params, packings)
    free, free_bound = build_relaxation(config.replace(relax={"fire_dashpots": False}), model,
                                        params, packings)
    assert damped.dashpots and not free.dashpots
    overlap = config.relax.overlap
    assert bound == jg.critical_time_step(model, params, particles, overlap)
    assert free_bound == jg.critical_time_step(model, params, particles, overlap,
                                               dashpots=False)
    assert free.dt_max == config.relax.dt * free_bound > 2 * damped.dt_max
    kept, kept_bound = build_relaxation(config, model, params, packings, bound=0.01)
    assert kept_bound == 0.01 and kept.dt_max == config.relax.dt * 0.01


def test_the_time_step_fraction_follows_the_law_unless_given():
    from jaxgran.config_sections import DEFAULT_DT

    hertz, hooke = Config(), Config.from_dict({"contact": {"normal": "hooke", "k_n": 2e3}})
    assert (hertz.relax.dt, hooke.relax.dt) == (DEFAULT_DT["hertz"], DEFAULT_DT["hooke"])
    assert DEFAULT_DT["hooke"] < DEFAULT_DT["hertz"]
    # replace() and a sweep's base fill the derived key in again from the new law ...
    assert hertz.replace(contact={"normal": "hooke"}).relax.dt == DEFAULT_DT["hooke"]
    assert hooke.replace(contact={"normal": "hertz"}).relax.dt == DEFAULT_DT["hertz"]
    assert "dt" not in hooke.to_dict(derived=False)["relax"]
    # ... the results header records the value used ...
    assert hooke.to_dict()["relax"]["dt"] == DEFAULT_DT["hooke"]
    # ... and a given fraction stays, whatever the law
    given = Config.from_dict({"relax": {"dt": 1}})
    assert given.relax.dt == 1.0 and isinstance(given.relax.dt, float)
    assert given.replace(contact={"normal": "hooke"}).relax.dt == 1.0
    assert Config.from_dict(hooke.to_dict()) == hooke  # the header's config resumes as is


def test_replace_validates():
    cfg = Config().replace(protocol={"n_cycles": 3})
    assert cfg.protocol.n_cycles == 3
    with pytest.raises(ConfigError, match="n_cycles"):
        Config().replace(protocol={"n_cycles": -1})
    with pytest.raises(ConfigError, match="unknown key"):
        Config().replace(protocol={"cycles": 3})


def test_relative_packing_files_resolve_next_to_the_toml(tmp_path):
    (tmp_path / "sub").mkdir()
    path = tmp_path / "sub" / "c.toml"
    path.write_text('[packing]\nfiles = ["a.npz", "b.data"]\n')
    cfg = Config.from_toml(path)
    assert cfg.packing.files == (str(tmp_path / "sub" / "a.npz"),
                                 str(tmp_path / "sub" / "b.data"))
    assert cfg.members == 2


@pytest.mark.parametrize("name", sorted(p.name for p in (ROOT / "experiments").glob("*.toml")))
def test_every_preset_is_valid(name):
    path = ROOT / "experiments" / name
    if "[sweep]" in path.read_text():  # a sweep file: every point's run is validated
        from jaxgran.sweep import load_sweep

        points = load_sweep(path).points
        assert points and all(pt.config.protocol.n_cycles >= 1 for pt in points)
        return
    cfg = Config.from_toml(path)
    assert cfg.protocol.n_cycles >= 1


def test_every_key_is_documented():
    doc = (ROOT / "docs" / "config.md").read_text()
    for section, values in Config().to_dict().items():
        assert f"[{section}]" in doc, section
        for key in values:
            assert re.search(rf"`{key}`", doc), f"[{section}].{key} is not in docs/config.md"


def test_the_walls_pay_for_friction_only_where_a_member_has_it():
    from jaxgran.build import build, build_model

    def config(mu_wall, friction=True):
        return Config.from_dict({"run": {"members": 2}, "packing": {"n": 12, "phi": 0.7},
                                 "contact": {"mu_wall": mu_wall, "friction": friction}})

    assert not build_model(config(0.0))[0].wall_friction
    assert build_model(config(0.2))[0].wall_friction
    assert not build_model(config(0.2, friction=False))[0].wall_friction
    # an ensemble whose members carry their own constants: one law for all of them
    rough, smooth = build_model(config(0.2))[1], build_model(config(0.0))[1]
    assert build(config(0.0), member_params=[smooth, rough]).model.wall_friction
    assert not build(config(0.0), member_params=[smooth, smooth]).model.wall_friction


def test_a_derivative_along_mu_wall_of_frictionless_walls_is_refused():
    import dataclasses

    import jaxgran as jg
    from jaxgran.gradients.directions import check_direction, system_tangent

    system = jg.System(jg.contact_params(k_n=1.0, k_t=0.3), jg.make_particles([0.5]),
                       jg.make_walls([0.0, 0.0], [1.0, 1.0]))
    lean = jg.ContactModel(wall_friction=False)
    check_direction(lean, system_tangent(system, mu=1.0).params)  # mu alone is fine
    with pytest.raises(ValueError, match="mu_wall needs the walls' friction"):
        check_direction(lean, system_tangent(system, mu_wall=1.0).params)
    check_direction(dataclasses.replace(lean, wall_friction=True),
                    system_tangent(system, mu_wall=1.0).params)
