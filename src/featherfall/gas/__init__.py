"""Grid gas simulator (MAC grid, Fedkiw/Stam/Jensen 2001 style) for building the motion database.

Public API::

    from featherfall.gas import GridSpec, GasSimulator, sample_velocity
"""
from .advect import ADVECTION_SCHEMES
from .confine import confinement_force
from .grid import GridSpec
from .interp import sample_velocity, sample_velocity_point
from .project import solve_neumann_dct
from .simulator import GasSimulator

__all__ = ["GridSpec", "GasSimulator", "sample_velocity", "sample_velocity_point",
           "confinement_force", "solve_neumann_dct", "ADVECTION_SCHEMES"]
