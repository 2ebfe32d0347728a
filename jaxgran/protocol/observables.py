"""Per-cycle observables of a training run, computed on the host from the step rows.

For each member and cycle n (numbered from 1):

* ``area`` A_n = ∮ P dΦ: the area of the polygon of the cycle's rows in the (Φ, P) plane,
  starting from the state the cycle starts in (the previous decompression's last row; for
  n = 1 the relaxed starting packing, step 0) and closed along P = 0.
* ``phi_max`` Φ_n(P_max): Φ at P = P_max exactly, interpolated linearly between the row
  that landed in ``[P_max, P_max (1 + p_tolerance)]`` and the accepted row before it (the
  landing window alone would leave an error of order dΦ/dP · p_tolerance · P_max, which is
  not small against late X_n); ``phi_landed`` and ``p_landed``: Φ and P on the landed row.
* ``compaction`` X_n = Φ_{n+1}(P_max) − Φ_n(P_max) (NaN for the last cycle).
* ``phi_start``, ``phi_end``: Φ where the loop starts and ends (loop closure: late loops
  should start and end at the same Φ).
* ``slip`` ΔE_f,n: frictional slip energy dissipated in the cycle; ``slip_normalised``
  S_n = ΔE_f,n / ΔE_f,1.
* ``network_change_pmax`` and ``network_change_end``: the fraction of the disk–disk contacts
  that differ from the previous cycle's at the same point (P_max, loop end), measured as
  |A △ B| / |A ∪ B| (0: an invariant contact network).
"""

from __future__ import annotations

import numpy as np

from jaxgran.protocol.training import COMPRESS, DECOMPRESS


def loop_area(phi: np.ndarray, p: np.ndarray) -> float:
    """Shoelace area of the loop through (phi, p), closed along P = 0."""
    x = np.concatenate([[phi[0]], phi, [phi[-1]]])
    y = np.concatenate([[0.0], p, [0.0]])
    return 0.5 * abs(float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)))


def phi_at(phi, p, p_max):
    """Φ at P = p_max on the segment between the row before landing and the landed row."""
    if p_max is None or phi.size < 2 or not p[0] < p_max <= p[1]:
        return phi[-1]
    return phi[0] + (phi[1] - phi[0]) * (p_max - p[0]) / (p[1] - p[0])


def network_change(a: np.ndarray, b: np.ndarray) -> float:
    """|A △ B| / |A ∪ B| for two sorted key arrays (0 if both are empty)."""
    union = np.union1d(a, b).size
    if union == 0:
        return 0.0
    return np.setxor1d(a, b, assume_unique=True).size / union


def cycle_table(rows: dict, contact_keys=None, p_max: float | None = None) -> dict:
    """Per-member, per-cycle observables as arrays of shape (members, cycles).

    Args:
      rows: the rows returned by :func:`~jaxgran.protocol.cycle.run_cycles` (or read back
        from a results file); each member's first row is its starting state.
      contact_keys: the turning-point contacts (default: ``rows["contact_keys"]``).
      p_max: the turning pressure, to interpolate Φ_n(P_max) at it (None: Φ on the landed
        row).
    """
    if contact_keys is None:
        contact_keys = rows["contact_keys"]
    members = np.unique(rows["member"])
    n_cycles = int(rows["cycle"].max())  # cycles count from 1; column n - 1 is cycle n
    shape = (members.size, n_cycles)
    out = {k: np.full(shape, np.nan) for k in (
        "area", "phi_max", "phi_landed", "p_landed", "phi_start", "phi_end", "slip", "compaction",
        "slip_normalised", "network_change_pmax", "network_change_end")}
    for m_index, m in enumerate(members):
        sel = rows["member"] == m
        cyc = rows["cycle"][sel]
        phi, p, slip = rows["phi"][sel], rows["pressure"][sel], rows["slip"][sel]
        landed = rows["landed"][sel]
        # slips while relaxing the starting packing (step 0) belong to no cycle
        start_phi, start_p, start_slip = phi[0], p[0], slip[0]
        for n in range(1, n_cycles + 1):
            c = (cyc == n)
            if n == 1:
                c[0] = False  # the start (step 0) carries cycle 1 but opens its loop
            if not c.any():
                continue
            loop_phi = np.concatenate([[start_phi], phi[c]])
            loop_p = np.concatenate([[start_p], p[c]])
            col = n - 1
            out["area"][m_index, col] = loop_area(loop_phi, loop_p)
            hit = np.flatnonzero(c & landed)
            if hit.size:
                k = hit[0]
                out["phi_landed"][m_index, col] = phi[k]
                out["p_landed"][m_index, col] = p[k]
                out["phi_max"][m_index, col] = phi_at(phi[k - 1:k + 1], p[k - 1:k + 1], p_max)
            out["phi_start"][m_index, col] = loop_phi[0]
            out["phi_end"][m_index, col] = phi[c][-1]
            out["slip"][m_index, col] = slip[c][-1] - start_slip
            start_phi, start_p, start_slip = phi[c][-1], p[c][-1], slip[c][-1]
        turning = contact_keys[int(m)]
        for point, name in ((COMPRESS, "network_change_pmax"), (DECOMPRESS, "network_change_end")):
            keys = {c: k for c, l, k in turning if l == point}
            for n in range(2, n_cycles + 1):
                if n in keys and n - 1 in keys:
                    out[name][m_index, n - 1] = network_change(keys[n - 1], keys[n])
    out["compaction"][:, :-1] = out["phi_max"][:, 1:] - out["phi_max"][:, :-1]
    with np.errstate(invalid="ignore", divide="ignore"):
        out["slip_normalised"] = out["slip"] / out["slip"][:, :1]
    return out
