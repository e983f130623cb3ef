"""Optimal-control solvers: the knot interface, the shooting problem and the DDP family."""

from .action import ActionData, ActionModel
from .ddp import IterationLog, Solution, SolverBoxFDDP, SolverDDP, SolverFDDP, StopReason, box_qp
from .lq import ActionModelLQ
from .problem import ShootingProblem

__all__ = [
    "ActionData",
    "ActionModel",
    "ActionModelLQ",
    "IterationLog",
    "ShootingProblem",
    "Solution",
    "SolverBoxFDDP",
    "SolverDDP",
    "SolverFDDP",
    "StopReason",
    "box_qp",
]
