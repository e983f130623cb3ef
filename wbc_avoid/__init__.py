"""wbc_avoid: whole-body MPC for humanoid obstacle avoidance with a proximity-sensing skin."""

from .config import CostSettings, MPCConfig, ReplanSettings, SolverSettings, Transcription
from .errors import InvalidInputError, ModelMismatchError, RobotFileError, SolverError, UnknownNameError, WbcAvoidError
from .mpc import AvoidMPC  # noqa: E402  (after robot: the MPC builds on it)
from .robot import Robot, load_h12, load_robot, robot_dir

__version__ = "0.1.0"

__all__ = [
    "AvoidMPC",
    "CostSettings",
    "InvalidInputError",
    "MPCConfig",
    "ModelMismatchError",
    "ReplanSettings",
    "Robot",
    "RobotFileError",
    "SolverError",
    "SolverSettings",
    "Transcription",
    "UnknownNameError",
    "WbcAvoidError",
    "load_h12",
    "load_robot",
    "robot_dir",
]
