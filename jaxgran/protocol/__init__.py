"""Loading protocols on the in-flight driver: the seam, the seed's cyclic training, the
quasi-static step (for replays), observables."""

from jaxgran.protocol.cycle import Recorder, build_training, run_cycles
from jaxgran.protocol.observables import cycle_table, loop_area, network_change
from jaxgran.protocol.seam import Observation, ProtocolMove
from jaxgran.protocol.step import (
    move_walls,
    quasi_static_step,
    quasi_static_step_batch,
)
from jaxgran.protocol.training import COMPRESS, DECOMPRESS, CyclicTraining, LoadingProtocol

__all__ = ["COMPRESS", "CyclicTraining", "DECOMPRESS", "LoadingProtocol", "Observation",
           "ProtocolMove", "Recorder", "build_training", "cycle_table", "loop_area",
           "move_walls", "network_change", "quasi_static_step",
           "quasi_static_step_batch", "run_cycles"]
