"""Demonstration data: the in-memory ``Demo`` and the robomimic/LIBERO HDF5 reader and writer."""

from agentic_vla.data.demo import Demo
from agentic_vla.data.hdf5 import read_demos, write_demos

__all__ = ["Demo", "read_demos", "write_demos"]
