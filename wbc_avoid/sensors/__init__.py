"""Skin sensor models (CPS, ToF) and coal clearances: differentiable predictions and MuJoCo ground truth."""

from .clearance import ClearanceData, ClearanceModel
from .cps import CPSConfig, CPSData, CPSModel, cps_distances_mujoco
from .tof import ToFConfig, ToFData, ToFModel, tof_depths_mujoco, vl53l5cx_output, zone_directions

__all__ = [
    "CPSConfig",
    "CPSData",
    "CPSModel",
    "ClearanceData",
    "ClearanceModel",
    "ToFConfig",
    "ToFData",
    "ToFModel",
    "cps_distances_mujoco",
    "tof_depths_mujoco",
    "vl53l5cx_output",
    "zone_directions",
]
