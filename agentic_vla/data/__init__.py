"""Demonstration data: the in-memory ``Demo`` and the robomimic/LIBERO HDF5 reader and writer."""

from agentic_vla.data.demo import Demo

__all__ = ["Demo"]
