"""File formats: starting configurations (.npz, LAMMPS data), extended-XYZ snapshots,
and the LAMMPS reference runner."""

from jaxgran.io.configuration import load_packing, read_extxyz, save_packing, write_extxyz

__all__ = ["load_packing", "read_extxyz", "save_packing", "write_extxyz"]
