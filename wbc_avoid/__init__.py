"""wbc_avoid: whole-body MPC for humanoid obstacle avoidance with a proximity-sensing skin."""

from .errors import InvalidInputError, ModelMismatchError, RobotFileError, SolverError, UnknownNameError, WbcAvoidError
from .mpc import AvoidMPC  # noqa: E402  (after robot: the MPC builds on it)
from .robot import Robot, load_h12, load_robot, robot_dir

__version__ = "0.1.0"

__all__ = [
    "AvoidMPC",
    "InvalidInputError",
    "ModelMismatchError",
    "Robot",
    "RobotFileError",
    "SolverError",
    "UnknownNameError",
    "WbcAvoidError",
    "load_h12",
    "load_robot",
    "robot_dir",
]
