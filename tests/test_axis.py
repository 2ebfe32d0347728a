"""Issue 15, defect 14: ``[protocol].axis``. Training a packing along y gives the rows of
training its transpose (x and y swapped) along x: the same physics up to the transpose.

Swapping x and y is a reflection: pressures, packing fractions and loop areas are
unchanged, the stress tensor has its x and y indices swapped, spins change sign. The two runs sum the same
contacts in the same order (slots are sorted by pair key, the disks keep their indices),
so they agree to round-off (the four walls' contributions are added in another order)."""

import numpy as np
import pytest

import jaxgran as jg
from jaxgran.config import Config
from jaxgran.runner import run


def _config(files, axis):
    return Config.from_dict({
        "run": {"name": f"axis{axis}", "seed": 3},
        "packing": {"files": [str(f) for f in files]},
        "protocol": {"p_max": 10.0, "strain_step": 3e-3, "n_cycles": 1, "axis": axis},
        "output": {"figures": False, "snapshots": False},
    })


@pytest.fixture(scope="module")
def both_axes(tmp_path_factory):
    folder = tmp_path_factory.mktemp("axis")
    along_x, along_y = [], []
    for k in range(2):
        p = jg.random_packing(32, phi=0.76, seed=3 + k)  # 57:102 box, x the short side
        along_x.append(folder / f"x{k}.npz")
        along_y.append(folder / f"y{k}.npz")
        np.savez(along_x[-1], position=p.position, radius=p.radius, lo=p.lo, hi=p.hi)
        np.savez(along_y[-1], position=p.position[:, ::-1], radius=p.radius, lo=p.lo[::-1],
                 hi=p.hi[::-1])
    x = run(_config(along_x, 0), folder / "x", progress=False)
    y = run(_config(along_y, 1), folder / "y", progress=False)
    return x, y


@pytest.mark.integration  # two training runs, ~50 s
def test_training_along_y_is_training_the_transpose_along_x(both_axes):
    x, y = both_axes
    assert x.header["cycles_done"] == y.header["cycles_done"] == 1
    np.testing.assert_array_equal(x.rows["member"], y.rows["member"])
    np.testing.assert_array_equal(x.rows["leg"], y.rows["leg"])
    assert x.rows["pressure"].size > 10 and np.max(x.rows["pressure"]) >= 10.0
    # round-off relative to the scale P_max, not to each P: near P = 0 a pressure is a small
    # difference of large contact forces (CI measured 8e-12 at P = 3.9e-6, 2e-6 relative)
    scale = 1e-10 * 10.0
    np.testing.assert_allclose(y.rows["pressure"], x.rows["pressure"], rtol=1e-9, atol=scale)
    np.testing.assert_allclose(y.rows["phi"], x.rows["phi"], rtol=1e-12)
    # sigma' = S sigma S^T with S the swap of x and y: both indices reversed
    np.testing.assert_allclose(y.rows["stress"], x.rows["stress"][:, ::-1, ::-1],
                               rtol=1e-9, atol=scale)
    # uniaxial loading makes the stress anisotropic, so the transpose is seen; had the
    # axis been ignored, the y run would have compressed the long side of its box
    loaded = x.rows["pressure"] > 1.0
    sxx, syy = x.rows["stress"][loaded, 0, 0], x.rows["stress"][loaded, 1, 1]
    assert np.all(np.abs(sxx - syy) > 1e-3 * (sxx + syy))
    assert np.all(x.table["area"] > 0)
    np.testing.assert_allclose(y.table["area"], x.table["area"], rtol=1e-7)
    np.testing.assert_allclose(y.table["phi_max"], x.table["phi_max"], rtol=1e-12)

