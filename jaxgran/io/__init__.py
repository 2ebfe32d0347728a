"""File formats: starting configurations (.npz, LAMMPS data), extended-XYZ snapshots,
LAMMPS-style trajectory dumps, and the LAMMPS reference runner."""

from jaxgran.io.configuration import load_packing, read_extxyz, save_packing, write_extxyz
from jaxgran.io.dump import read_dump

__all__ = ["load_packing", "read_dump", "read_extxyz", "save_packing", "write_extxyz"]
