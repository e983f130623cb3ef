"""Costs of the whole-body MPC: norms, residuals and weighted sums of terms.

A cost term is ``weight * norm(residual(x, u))`` as in MuJoCo MPC; a
:class:`CostSum` adds terms by name and returns Gauss–Newton derivatives in the
tangent space of the state, as Crocoddyl's ``CostModelSum`` does.
"""

from __future__ import annotations

from ..errors import WbcAvoidError


class CostConfigError(WbcAvoidError, ValueError):
    """A norm, residual or cost term is configured inconsistently (bad parameter, dimension, name)."""


from .cost_sum import CostSum, CostSumData, CostTerm, CostTermData  # noqa: E402
from .norms import SINGULAR_HESSIAN_FLOOR, Norm, NormKind  # noqa: E402
from .residuals import (  # noqa: E402
    OBSTACLE,
    CoMPositionResidual,
    ControlResidual,
    FramePlacementData,
    FramePlacementResidual,
    FrameTranslationResidual,
    LinearStateResidual,
    Residual,
    ResidualData,
    StateResidual,
)

__all__ = [
    "OBSTACLE",
    "SINGULAR_HESSIAN_FLOOR",
    "CoMPositionResidual",
    "ControlResidual",
    "CostConfigError",
    "CostSum",
    "CostSumData",
    "CostTerm",
    "CostTermData",
    "FramePlacementData",
    "FramePlacementResidual",
    "FrameTranslationResidual",
    "LinearStateResidual",
    "Norm",
    "NormKind",
    "Residual",
    "ResidualData",
    "StateResidual",
]
