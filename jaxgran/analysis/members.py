"""The compaction exponent member by member: is the ensemble's X_n = a n^−b a mixture?

The ensemble fit (:func:`jaxgran.analysis.fit.fit_compaction`) fits the mean X_n. When
members compact at different rates (some settle into X_n ∝ 1/n, some keep rearranging),
the mean is carried by those that keep compacting, and its b says little about a typical
packing. :func:`member_compaction_exponents` gives each member's own b: an unweighted
least-squares line through log X_n against log n over the cycles from ``n_min`` on where
X_n > 0 (a cycle that dilated has no logarithm and is left out, and counted). X_n is a
difference of packing fractions, so the exponents are dimensionless.
"""

from __future__ import annotations

import numpy as np

__all__ = ["member_compaction_exponents"]


def member_compaction_exponents(compaction, *, n_min: int = 1, min_points: int = 3) -> dict:
    """Each member's b of X_n = a n^−b, and their spread.

    Args:
      compaction: (members, cycles) X_n, cycle n in column n − 1 (NaN where not known yet).
      n_min: the first cycle used.
      min_points: a member with fewer positive X_n in the range gets no b (None).

    Returns:
      A JSON-ready dict: ``b`` (one per member, None where too few points), ``points``
      (positive X_n used per member), ``left_out`` (cycles in range with X_n ≤ 0, per
      member), ``median``, ``q25``, ``q75``, ``min``, ``max`` (over members with a b),
      ``n_min`` and ``n_max`` (the range of n).
    """
    x = np.asarray(compaction, float)
    n = np.arange(1, x.shape[1] + 1, dtype=float)
    b, points, left_out = [], [], []
    for row in x:
        known = np.isfinite(row) & (n >= n_min)
        use = known & (row > 0)
        points.append(int(use.sum()))
        left_out.append(int((known & ~use).sum()))
        if use.sum() < min_points:
            b.append(None)
            continue
        slope = np.polyfit(np.log(n[use]), np.log(row[use]), 1)[0]
        b.append(float(-slope))
    known = np.any(np.isfinite(x), axis=0)
    values = np.array([v for v in b if v is not None])
    spread = (dict(median=float(np.median(values)), q25=float(np.percentile(values, 25)),
                   q75=float(np.percentile(values, 75)), min=float(values.min()),
                   max=float(values.max())) if values.size else
              dict(median=None, q25=None, q75=None, min=None, max=None))
    return dict(b=b, points=points, left_out=left_out, n_min=int(n_min),
                n_max=int(n[known].max()) if known.any() else None, **spread)
