"""Cyclic uniaxial training: the quasi-static step, the ensemble driver, observables."""

from jaxgran.protocol.cycle import COMPRESS, DECOMPRESS, LoadingProtocol, run_cycles
from jaxgran.protocol.observables import cycle_table, loop_area, network_change
from jaxgran.protocol.step import (
    move_walls,
    prepare_step,
    quasi_static_step,
    quasi_static_step_batch,
)

__all__ = ["COMPRESS", "DECOMPRESS", "LoadingProtocol", "cycle_table", "loop_area",
           "move_walls", "network_change", "prepare_step", "quasi_static_step",
           "quasi_static_step_batch", "run_cycles"]
