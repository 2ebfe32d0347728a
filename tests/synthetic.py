"""A small synthetic :class:`~jaxgran.results.Results` for the host-side tests (analysis
display, plots, CSV): hysteresis loops drawn by hand, no simulation.

Each member starts at Φ ≈ 0.84 and P ≈ 0 (step 0). Cycle n compresses along
P = P_max ((Φ − Φ_s) / w)^1.5 to just above P_max (the landed row) and decompresses along a
steeper curve that ends X_n = 2e-3 n^-1 above where the cycle started, so loops shrink and
compact as n grows. Contacts at the turning points change less from cycle to cycle.
"""

from __future__ import annotations

import numpy as np

from jaxgran.protocol.observables import cycle_table
from jaxgran.results import FORMAT, UNITS, VERSION

P_MAX, N_DISKS, MU = 2.0, 40, 0.5


def synthetic_results(cycles: int = 6, members: int = 3, *, steps: int = 8, seed: int = 0):
    from jaxgran.config import Config
    from jaxgran.results import Results

    rng = np.random.default_rng(seed)
    fields = {k: [] for k in ("member", "cycle", "leg", "phi", "pressure", "slip", "landed",
                              "status", "iterations")}
    keys = []

    def add(m, c, leg, phi, p, slip, landed=False):
        for key, value in zip(fields, (m, c, leg, phi, p, slip, landed, 0, 100)):
            fields[key].append(value)

    for m in range(members):
        phi_s, slip, width = 0.84 + 1e-3 * m, 0.0, 0.02 * (1 + 0.05 * rng.normal())
        add(m, 1, 0, phi_s, 1e-6, slip)  # the start carries cycle 1 (cycles from 1)
        turning, pool = [], np.arange(0, 40 * N_DISKS, 7)
        for c in range(cycles):
            n = c + 1
            top = phi_s + width
            x = np.linspace(0, 1, steps + 1)[1:]
            p = P_MAX * x ** 1.5
            p[-1] = P_MAX * 1.004
            for k, (f, q) in enumerate(zip(phi_s + width * x, p)):
                slip += 1e-3 / n
                add(m, n, 0, f, q, slip, landed=k == steps - 1)
            phi_e = phi_s + 2e-3 / n * (1 + 0.1 * rng.normal())
            exponent = 1.5 + 2.0 / n
            x = np.linspace(1, 0, steps + 1)[1:]
            for f, q in zip(phi_e + (top - phi_e) * x, P_MAX * x ** exponent + 1e-6):
                slip += 5e-4 / n
                add(m, n, 1, f, q, slip)
            changed = max(1, len(pool) // (4 * n))
            for leg in (0, 1):
                chosen = np.sort(rng.choice(pool, len(pool) - changed, replace=False))
                turning.append((n, leg, chosen.astype(np.int64)))
            phi_s = phi_e
        keys.append(turning)
    rows = {k: np.asarray(v) for k, v in fields.items()}
    table = cycle_table(rows, keys, p_max=P_MAX)
    config = Config().replace(run={"name": "synthetic", "members": members},
                              contact={"mu": MU},
                              protocol={"p_max": P_MAX, "n_cycles": cycles})
    header = dict(format=FORMAT, version=VERSION, units=UNITS, config=config.to_dict(),
                  members=members, n=N_DISKS, cycles_done=cycles, complete=True,
                  relaxations=int(rows["status"].size), not_converged=0, wall_time_s=1.0)
    return Results(header=header, rows=rows, table=table, contact_keys=keys)
