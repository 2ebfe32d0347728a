"""Universality sweeps: a grid of runs over configuration keys (``jaxgran sweep``).

* :mod:`~jaxgran.sweep.spec`: the sweep file, its validation and the grid's points,
  grouped into ensembles (points that differ only in contact constants run together);
* :mod:`~jaxgran.sweep.execute`: running the groups, each point's results in its folder;
* :mod:`~jaxgran.sweep.summary`: the per-point fits as a table (text, CSV);
* :mod:`~jaxgran.sweep.collapse`: the collapse figure.

The file format is documented in ``docs/sweeps.md``. Example::

    sweep = load_sweep("experiments/sweep_mu.toml")
    run_sweep(sweep, "out/sweep_mu")
    print(format_summary(summarize(sweep, "out/sweep_mu")))
"""

from jaxgran.sweep.execute import run_sweep, split_ensemble
from jaxgran.sweep.spec import CONTACT_LEAVES, Group, Point, Sweep, load_sweep
from jaxgran.sweep.summary import format_summary, summarize, write_summary, write_summary_csv

__all__ = ["CONTACT_LEAVES", "Group", "Point", "Sweep", "format_summary", "load_sweep",
           "run_sweep", "split_ensemble", "summarize", "write_summary", "write_summary_csv"]
