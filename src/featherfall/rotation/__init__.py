"""Rotation refinement (§6): orientations of each object along its optimised path from air loads
(the paper's rasterised drag torque, or a quasi-steady thin-plate model beyond it)."""

from .dynamics import MODES, AirLoads, RotationParams, Rotor, rotate_object, signed_tilt, simulate_free_plate
from .raster import C_D, PIXELS, RHO_AIR, drag_torque, plane_frame
from .run import rotate_animation
from .shapes import flat_plate

__all__ = ["C_D", "MODES", "PIXELS", "RHO_AIR", "AirLoads", "RotationParams", "Rotor", "drag_torque", "flat_plate",
           "plane_frame", "rotate_animation", "rotate_object", "signed_tilt", "simulate_free_plate"]
