"""Whole-body dynamics: rigid-contact forward dynamics, actuation models and the discrete knot.

* :class:`ContactDynamics` / :class:`ContactDynamicsData`: a(q, v, tau) and the
  contact forces with rigid 6D contacts (Pinocchio constraint dynamics), and
  their analytical derivatives.
* :class:`TorqueActuation`, :class:`PDActuation`: tau from u.
* :class:`IntegratedActionModel` / :class:`IntegratedActionData`: the
  semi-implicit Euler step (implicit PD) with its derivatives Fx, Fu, plus costs.
"""

from .actuation import ActuationData, PDActuation, TorqueActuation
from .contact import ContactDynamics, ContactDynamicsData
from .integrated import IntegratedActionData, IntegratedActionModel

__all__ = [
    "ActuationData",
    "ContactDynamics",
    "ContactDynamicsData",
    "IntegratedActionData",
    "IntegratedActionModel",
    "PDActuation",
    "TorqueActuation",
]
