"""Converters from public datasets and solver output to the project's dataset format.

`python -m data_tools.convert {deforming_plate,cavity_grasping,series,abaqus} SRC --out DIR`
(see docs/converters.md); the same conversions as functions below.
"""

from data_tools.convert.abaqus import convert_abaqus
from data_tools.convert.cavity_grasping import convert_cavity_grasping
from data_tools.convert.common import ConvertError, FrameWindow
from data_tools.convert.deforming_plate import convert_deforming_plate
from data_tools.convert.series import FieldMap, KinematicSpec, convert_series

__all__ = [
    "ConvertError",
    "FieldMap",
    "FrameWindow",
    "KinematicSpec",
    "convert_abaqus",
    "convert_cavity_grasping",
    "convert_deforming_plate",
    "convert_series",
]
