"""Configuration files: .npz and LAMMPS round trips, load validation, polydisperse radii,
extended XYZ frames."""

import re

import numpy as np
import pytest

import jaxgran as jg
from jaxgran.io.configuration import load_packing, read_extxyz, save_packing, write_extxyz
from jaxgran.io.lammps import write_data


def _packing(n=12, seed=7):
    """Disks on a loose grid between walls at lo = (-1, 2), irrational-looking floats."""
    rng = np.random.default_rng(seed)
    radius = jg.bidisperse_radii(n)
    lo = np.array([-1.0, 2.0]) + rng.uniform(0, 1e-3, 2)
    cols = 4
    grid = np.stack([np.arange(n) % cols, np.arange(n) // cols], axis=1) * 1.6 + 0.8
    position = lo + grid + rng.uniform(-0.05, 0.05, (n, 2))
    hi = lo + np.array([cols, -(-n // cols)]) * 1.6 + rng.uniform(0, 1e-3, 2)
    mass = rng.uniform(0.5, 2.0, n)
    return jg.Packing(position=position, radius=radius, mass=mass, lo=lo, hi=hi, seed=seed)


def test_npz_round_trip_is_bit_exact(tmp_path):
    packing = _packing()
    path = tmp_path / "p.npz"
    save_packing(path, packing)
    back = load_packing(path)
    for key in ("position", "radius", "mass", "lo", "hi"):
        np.testing.assert_array_equal(getattr(back, key), getattr(packing, key))
        assert getattr(back, key).dtype == np.float64
    assert back.seed == 7 and isinstance(back.seed, int)
    assert [p.name for p in tmp_path.iterdir()] == ["p.npz"]  # no temporary left behind

    unseeded = jg.Packing(packing.position, packing.radius, packing.mass, packing.lo,
                          packing.hi, seed=None)
    save_packing(path, unseeded)  # replaces the first file
    assert load_packing(path).seed is None


def test_npz_defaults_mass_to_ones(tmp_path):
    packing = _packing()
    path = tmp_path / "nomass.npz"
    np.savez(path, position=packing.position, radius=packing.radius, lo=packing.lo,
             hi=packing.hi)
    back = load_packing(path)
    np.testing.assert_array_equal(back.mass, np.ones(12))
    assert back.seed is None


def test_lammps_data_round_trip(tmp_path):
    packing = _packing()
    path = tmp_path / "p.data"
    write_data(path, packing.position, packing.radius, packing.lo, packing.hi, packing.mass)
    back = load_packing(path)
    for key in ("position", "radius", "lo", "hi"):
        np.testing.assert_array_equal(getattr(back, key), getattr(packing, key))
    # mass goes through density = m / (4/3 pi r^3) and back: an ulp or so
    np.testing.assert_allclose(back.mass, packing.mass, rtol=1e-12, atol=0)
    assert back.seed is None


def _save_raw(path, **arrays):
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize("change, pattern", [
    (lambda a: [a.pop("radius"), a.pop("hi")], r"missing array\(s\) radius, hi"),
    (lambda a: a["position"].__setitem__((3, 0), a["hi"][0] + 0.1),
     r"1 disk\(s\) not inside the walls.*disk 3.*move the disks inside or widen"),
    (lambda a: a["position"].__setitem__((0, 1), a["lo"][1] + a["radius"][0] - 0.051),
     r"disk 0 .*not inside|not inside.*disk 0"),
    (lambda a: a["radius"].__setitem__(5, 0.0), r"radius must be > 0.*disk 5"),
    (lambda a: a["radius"].__setitem__(5, -0.5), r"radius must be > 0.*disk 5"),
    (lambda a: a["mass"].__setitem__(2, 0.0), r"mass must be > 0.*disk 2"),
    (lambda a: a.__setitem__("hi", np.array([a["hi"][0], a["lo"][1]])),
     r"walls hi=.* must exceed lo="),
    (lambda a: a["position"].__setitem__((1, 1), np.nan), r"position has non-finite"),
    (lambda a: a.__setitem__("radius", a["radius"][:-1]),
     r"radius must have shape \(12,\)"),
    (lambda a: a.__setitem__("position", a["position"][:, :1]),
     r"position must have shape \(N, 2\)"),
], ids=["missing", "outside", "poke-past-slack", "radius-zero", "radius-negative",
        "mass-zero", "hi-le-lo", "nan", "radius-shape", "position-shape"])
def test_load_validation_names_the_problem(tmp_path, change, pattern):
    packing = _packing()
    arrays = {key: np.array(getattr(packing, key)) for key in
              ("position", "radius", "mass", "lo", "hi")}
    path = _save_raw(tmp_path / "bad.npz", **arrays)
    load_packing(path)  # the unmodified file is valid
    change(arrays)
    path = _save_raw(tmp_path / "bad.npz", **arrays)
    with pytest.raises(ValueError, match=pattern) as info:
        load_packing(path)
    assert "bad.npz" in str(info.value)


def test_load_accepts_disks_touching_the_walls_within_slack(tmp_path):
    packing = _packing()
    position = packing.position.copy()
    position[0] = packing.lo + packing.radius[0] - 0.049  # within the default 0.05 slack
    position[1, 0] = packing.hi[0] - packing.radius[1]
    path = _save_raw(tmp_path / "edge.npz", position=position, radius=packing.radius,
                     lo=packing.lo, hi=packing.hi)
    np.testing.assert_array_equal(load_packing(path).position, position)
    position[2, 1] = packing.lo[1] + packing.radius[2] - 0.06  # a squeezed packing
    path = _save_raw(tmp_path / "edge.npz", position=position, radius=packing.radius,
                     lo=packing.lo, hi=packing.hi)
    with pytest.raises(ValueError, match=r"disk 2 .*raise it"):
        load_packing(path)
    np.testing.assert_array_equal(load_packing(path, wall_slack=0.07).position, position)


def test_lammps_validation_names_the_file(tmp_path):
    packing = _packing()
    path = tmp_path / "flat.data"
    position = packing.position.copy()
    position[4, 1] = packing.hi[1] - 0.1  # centre inside the box, disk edge outside
    write_data(path, position, packing.radius, packing.lo, packing.hi)
    with pytest.raises(ValueError, match=r"flat\.data: 1 disk\(s\) not inside.*disk 4"):
        load_packing(path)
    path.write_text("not a data file\n\n3 atoms\n")
    with pytest.raises(ValueError, match=r"flat\.data: not a readable LAMMPS data file"):
        load_packing(path)


def test_save_packing_needs_npz_suffix(tmp_path):
    with pytest.raises(ValueError, match=r"ending in \.npz"):
        save_packing(tmp_path / "p.data", _packing())


def test_polydisperse_radii_counts_and_prefixes():
    diameters = (1.0, 1.1, 1.2, 1.4)
    radius = jg.polydisperse_radii(40, diameters)
    assert radius.shape == (40,)
    values, counts = np.unique(radius, return_counts=True)
    np.testing.assert_array_equal(values, np.array(diameters) / 2)
    np.testing.assert_array_equal(counts, [10, 10, 10, 10])
    for m in range(4, 41):  # every prefix balanced: counts differ by at most one
        prefix = np.array([np.sum(radius[:m] == d / 2) for d in diameters])
        assert prefix.max() - prefix.min() <= 1, m
    np.testing.assert_array_equal(jg.polydisperse_radii(3, (1.0, 1.4, 2.0)),
                                  [0.5, 0.7, 1.0])
    np.testing.assert_array_equal(jg.polydisperse_radii(4), [0.5, 0.55, 0.6, 0.7])


@pytest.mark.parametrize("n, diameters, pattern", [
    (3, (1.0, 1.1, 1.2, 1.4), r"n=3 must be an integer >= len\(diameters\) = 4"),
    (4.5, (1.0, 1.4), r"must be an integer"),
    (4, (), r"non-empty"),
    (4, ((1.0, 1.4),), r"1-D"),
    (4, (1.0, 0.0), r"finite and > 0"),
    (4, (1.0, -1.4), r"finite and > 0"),
    (4, (1.0, np.inf), r"finite and > 0"),
])
def test_polydisperse_radii_rejects_bad_input(n, diameters, pattern):
    with pytest.raises(ValueError, match=pattern):
        jg.polydisperse_radii(n, diameters)


def test_random_packing_with_polydisperse_radii(tmp_path):
    radius = jg.polydisperse_radii(40)
    packing = jg.random_packing(40, phi=0.7, seed=3, radius=radius)
    np.testing.assert_array_equal(packing.radius, radius)
    # FIRE stops at force tolerance 1e-3 with k_n = 1, so wall overlaps of ~1e-3 remain
    # (measured 8e-4 for this seed); a disk left outside would overlap by ~radius.
    slack = 2e-3
    assert np.all(packing.position - radius[:, None] >= packing.lo - slack)
    assert np.all(packing.position + radius[:, None] <= packing.hi + slack)
    path = tmp_path / "poly.npz"
    save_packing(path, packing)
    np.testing.assert_array_equal(load_packing(path, wall_slack=slack).radius, radius)


# One extended-XYZ comment line: key=value items, values quoted or bare.
_COMMENT = re.compile(r'\s*(?:[A-Za-z_][\w.\-]*=(?:"[^"]*"|[^\s"=]+)\s*)+\Z')
_PROPERTIES = re.compile(r'(?:^|\s)Properties=((?:[A-Za-z_]\w*:[SRIL]:\d+)'
                         r'(?::[A-Za-z_]\w*:[SRIL]:\d+)*)(?:\s|$)')
_NUM = r"[-+]?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?"
_LATTICE = re.compile(rf'Lattice="({_NUM}(?: {_NUM}){{8}})"')


def test_extxyz_two_frames_round_trip(tmp_path):
    packing = _packing()
    path = tmp_path / "run.xyz"
    fields = [{"cycle": 3, "leg": "compression", "P": 2.0, "phi": 0.84, "units": "reduced"},
              {"cycle": 4, "leg": "two words", "label": "12", "done": True}]
    rng = np.random.default_rng(1)
    velocity, force = rng.normal(size=(12, 2)), rng.normal(size=(12, 2))
    path.write_text("old content\n")
    write_extxyz(path, packing.position, packing.radius, packing.lo, packing.hi,
                 append=False, comment_fields=fields[0])
    moved = packing.position + 1e-3 / 3
    write_extxyz(path, moved, packing.radius, packing.lo, packing.hi,
                 comment_fields=fields[1], velocity=velocity, force=force)

    lines = path.read_text().splitlines()
    assert len(lines) == 2 * (2 + 12)
    for header, body, extra in ((lines[1], lines[2:14], ""),
                                (lines[15], lines[16:28], ":velo:R:3:force:R:3")):
        assert _COMMENT.match(header), header
        properties = _PROPERTIES.search(header).group(1)
        assert properties == "species:S:1:pos:R:3:radius:R:1:size_class:I:1" + extra
        width = sum(int(c) for c in properties.split(":")[2::3])
        assert all(len(row.split()) == width for row in body)
        assert 'pbc="F F T"' in header
        assert all(row.split()[3] == "0.0" for row in body)  # z = 0
        lattice = np.array(_LATTICE.search(header).group(1).split(), float).reshape(3, 3)
        np.testing.assert_array_equal(lattice, np.diag([*(packing.hi - packing.lo), 1.0]))
    assert "leg=compression" in lines[1] and 'leg="two words"' in lines[15]

    frames = read_extxyz(path)
    assert len(frames) == 2
    for frame, pos, info in zip(frames, (packing.position, moved), fields):
        np.testing.assert_array_equal(frame["position"], pos)
        np.testing.assert_array_equal(frame["radius"], packing.radius)
        np.testing.assert_array_equal(frame["lo"], packing.lo)
        # hi = lo + (hi - lo) need not round back to the same double
        np.testing.assert_allclose(frame["hi"], packing.hi, rtol=0, atol=1e-14)
        np.testing.assert_array_equal(frame["origin"], [*packing.lo, -0.5])
        np.testing.assert_array_equal(frame["pbc"], [False, False, True])
        assert frame["info"] == info
        assert all(type(frame["info"][k]) is type(v) for k, v in info.items())
        np.testing.assert_array_equal(frame["species"],
                                      np.where(packing.radius == 0.5, "H", "He"))
        np.testing.assert_array_equal(frame["size_class"], np.where(packing.radius == 0.5, 1, 2))
    np.testing.assert_array_equal(frames[1]["velocity"], velocity)
    np.testing.assert_array_equal(frames[1]["force"], force)
    assert "velocity" not in frames[0]


def test_extxyz_polydisperse_species_and_bad_fields(tmp_path):
    radius = jg.polydisperse_radii(8, (1.4, 1.0, 1.2))
    position = np.stack([np.arange(8) * 1.5 + 1.0, np.ones(8)], axis=1)
    path = tmp_path / "poly.xyz"
    write_extxyz(path, position, radius, [0, 0], [13, 2], append=False)
    (frame,) = read_extxyz(path)
    np.testing.assert_array_equal(frame["species"], ["Li", "H", "He"] * 2 + ["Li", "H"])
    np.testing.assert_array_equal(frame["size_class"], [3, 1, 2] * 2 + [3, 1])
    assert frame["info"] == {}
    write_extxyz(path, position, np.full(8, 0.5), [0, 0], [13, 2], append=False)
    assert set(read_extxyz(path)[0]["species"]) == {"H"}
    for fields in ({"Lattice": 1}, {"two words": 1}):
        with pytest.raises(ValueError, match="plain identifier"):
            write_extxyz(path, position, radius, [0, 0], [13, 2], comment_fields=fields)
    with pytest.raises(TypeError, match="values must be"):
        write_extxyz(path, position, radius, [0, 0], [13, 2], comment_fields={"a": [1]})
