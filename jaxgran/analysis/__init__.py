"""Analysis of finished runs: power-law fits of per-cycle observables, with a bootstrap."""

from jaxgran.analysis.fit import (
    BootstrapFit,
    PowerLawFit,
    bootstrap_power_law,
    fit_compaction,
    fit_loop_areas,
    fit_power_law,
)
from jaxgran.analysis.members import member_compaction_exponents

__all__ = ["BootstrapFit", "PowerLawFit", "bootstrap_power_law", "fit_compaction",
           "fit_loop_areas", "fit_power_law", "member_compaction_exponents"]
