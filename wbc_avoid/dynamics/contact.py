"""Forward dynamics of a floating-base robot with rigid 6D contacts (Pinocchio constraint dynamics).

:class:`ContactDynamics` is stateless: it holds the Pinocchio model, the contact
frames and the Baumgarte gains. :meth:`ContactDynamics.create_data` returns a
:class:`ContactDynamicsData` with every buffer preallocated (Pinocchio data,
constraint models and datas, derivative matrices).

* ``calc(data, q, v, tau)`` solves

      M(q) a + h(q, v) = tau + J(q)^T lambda,   J a + Jdot v = a_des

  for the acceleration ``a`` (nv) and the contact forces ``lambda`` (6 per
  contact, stacked in contact order: linear force [N] then torque [N m], both
  expressed in the LOCAL contact frame, acting on the robot). ``a_des`` is the
  Baumgarte correction ``-Kp e - Kd J v`` (zero with the default zero gains,
  i.e. the feet keep their velocity); ``e`` is the log error of the contact
  frame w.r.t. its reference placement in the world.
* ``calc_diff(data, q, v, tau)`` fills ``da_dq``, ``da_dv``, ``da_dtau``,
  ``dlam_dq``, ``dlam_dv``, ``dlam_dtau``; derivatives w.r.t. q are w.r.t. the
  tangent space (q ⊕ dq). It must follow ``calc`` at the same point.

With no contact the model falls back to ``pin.aba`` / ``pin.computeABADerivatives``
(lambda is then empty).

Joint armature (``model.armature``) is part of the joint-space inertia in both
cases; :meth:`ContactDynamics.with_added_armature` builds the same dynamics on a
copy of the model with extra armature (used by the implicit PD step, see
:mod:`wbc_avoid.dynamics.integrated`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pinocchio as pin

from ..errors import InvalidInputError, UnknownNameError

__all__ = ["ContactDynamics", "ContactDynamicsData"]


def _frame_id(model: pin.Model, frame: int | str) -> int:
    if isinstance(frame, str):
        if not model.existFrame(frame):
            raise UnknownNameError(f"unknown contact frame {frame!r}")
        return int(model.getFrameId(frame))
    fid = int(frame)
    if not 0 <= fid < model.nframes:
        raise UnknownNameError(f"contact frame id {fid} out of range (model has {model.nframes} frames)")
    return fid


class ContactDynamicsData:
    """Buffers of one :class:`ContactDynamics` evaluation.

    Attributes:
        pin_data: Pinocchio data of the dynamics model (after ``calc`` it holds the
            kinematics at q, v of that model).
        constraint_models, constraint_datas: Pinocchio constraint models (a copy per
            data, so references can be changed without touching the model) and datas.
        a: acceleration (nv; view of Pinocchio's ``ddq``).
        lam: contact forces (6 per contact, LOCAL frame; view of Pinocchio's ``lambda_c``).
        da_dq, da_dv, da_dtau: (nv, nv).
        dlam_dq, dlam_dv, dlam_dtau: (nc, nv) with nc = 6 * number of contacts.

    ``lam`` and the derivatives are views of the Pinocchio data's buffers: they
    are overwritten by the next ``calc`` / ``calc_diff`` on this data (copy them
    to keep them).
    """

    def __init__(self, model: ContactDynamics) -> None:
        nv, nc = model.nv, model.nc
        self.pin_data = model.model.createData()
        self.constraint_models = pin.StdVec_RigidConstraintModel()
        self.constraint_datas = pin.StdVec_RigidConstraintData()
        for cm in model.constraint_models:
            cm_copy = pin.RigidConstraintModel(cm)
            self.constraint_models.append(cm_copy)
            self.constraint_datas.append(cm_copy.createData())
        if nc:
            pin.initConstraintDynamics(model.model, self.pin_data, self.constraint_models, self.constraint_datas)
        self.a = np.zeros(nv)
        # The force vector and the derivative matrices are views of Pinocchio's own
        # buffers (``lambda_c``, ``ddq_dq``, ..., ``dlambda_dtau``), which the Python
        # bindings return without copying: binding them once avoids any copy per call.
        # Evaluate once at the neutral configuration so they exist and have their size.
        q0, z = pin.neutral(model.model), np.zeros(nv)
        model.calc(self, q0, z, z)
        # ``a`` is Pinocchio's own ``ddq`` (which constraintDynamics and aba fill), as ``lam`` below.
        self.a = self.pin_data.ddq
        if nc:
            self.lam = self.pin_data.lambda_c
            derivs = pin.computeConstraintDynamicsDerivatives(
                model.model, self.pin_data, self.constraint_models, self.constraint_datas, model.prox_settings
            )
            self.da_dq, self.da_dv, self.da_dtau, self.dlam_dq, self.dlam_dv, self.dlam_dtau = derivs
        else:
            self.lam = np.zeros(0)
            self.da_dq, self.da_dv, self.da_dtau = pin.computeABADerivatives(model.model, self.pin_data, q0, z, z)
            self.dlam_dq, self.dlam_dv, self.dlam_dtau = (np.zeros((0, nv)) for _ in range(3))

    @property
    def forces(self) -> np.ndarray:
        """Contact forces (nc); same array as ``lam``."""
        return self.lam


class ContactDynamics:
    """Forward dynamics with rigid 6D contacts on a set of frames (possibly empty).

    Args:
        model: Pinocchio model with a free-flyer root (it is referenced, not copied).
        contact_frames: frame names or ids; each becomes a 6D contact whose
            constraint frame is the frame itself (LOCAL).
        kp, kd: Baumgarte gains [1/s², 1/s] of every contact (0 = pure
            acceleration constraint, the default).
        references: world placement (``pin.SE3``) the Baumgarte position term
            pulls each contact frame to; defaults to the frame placements at
            ``reference_q`` if given, else at the model's neutral configuration.
            Irrelevant when ``kp`` is 0.
        reference_q: configuration at which the default references are taken.
        prox_settings: ``pin.ProximalSettings`` of the constraint solver
            (default: Pinocchio's, 1e-12 accuracy, 1 iteration: exact for
            non-redundant contacts).
    """

    def __init__(
        self,
        model: pin.Model,
        contact_frames: Sequence[int | str] = (),
        *,
        kp: float = 0.0,
        kd: float = 0.0,
        references: Sequence[pin.SE3] | None = None,
        reference_q: np.ndarray | None = None,
        prox_settings: pin.ProximalSettings | None = None,
    ) -> None:
        self.model = model
        self.nq, self.nv = model.nq, model.nv
        self.frame_ids = tuple(_frame_id(model, f) for f in contact_frames)
        self.frame_names = tuple(model.frames[f].name for f in self.frame_ids)
        self.nc = 6 * len(self.frame_ids)
        self.kp, self.kd = float(kp), float(kd)
        self.prox_settings = pin.ProximalSettings() if prox_settings is None else prox_settings
        if references is None:
            q_ref = pin.neutral(model) if reference_q is None else np.asarray(reference_q, dtype=float)
            d = model.createData()
            pin.framesForwardKinematics(model, d, q_ref)
            references = [pin.SE3(d.oMf[f]) for f in self.frame_ids]
        references = list(references)
        if len(references) != len(self.frame_ids):
            raise InvalidInputError(f"{len(references)} references for {len(self.frame_ids)} contacts")
        self.references = tuple(pin.SE3(r) for r in references)
        self.constraint_models = pin.StdVec_RigidConstraintModel()
        for fid, ref in zip(self.frame_ids, self.references, strict=True):
            frame = model.frames[fid]
            cm = pin.RigidConstraintModel(pin.ContactType.CONTACT_6D, model, frame.parentJoint, frame.placement, 0, ref, pin.LOCAL)
            cm.name = frame.name
            cm.setBaumgarteCorrectorParameters(pin.BaumgarteCorrectorParameters(self.kp, self.kd))
            self.constraint_models.append(cm)

    # ----------------------------------------------------------------- builders
    def with_added_armature(self, extra: np.ndarray) -> ContactDynamics:
        """The same contacts and gains on a copy of the model whose armature is increased by ``extra`` (nv)."""
        extra = np.asarray(extra, dtype=float)
        if extra.shape != (self.nv,):
            raise InvalidInputError(f"extra armature must have shape ({self.nv},), got {extra.shape}")
        model = pin.Model(self.model)
        model.armature = self.model.armature + extra
        return ContactDynamics(model, self.frame_ids, kp=self.kp, kd=self.kd, references=self.references, prox_settings=self.prox_settings)

    def create_data(self) -> ContactDynamicsData:
        return ContactDynamicsData(self)

    # --------------------------------------------------------------- evaluation
    def calc(self, data: ContactDynamicsData, q: np.ndarray, v: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Acceleration ``data.a`` (returned) and contact forces ``data.lam`` at (q, v, tau)."""
        if self.nc:
            pin.constraintDynamics(self.model, data.pin_data, q, v, tau, data.constraint_models, data.constraint_datas, self.prox_settings)
        else:
            pin.aba(self.model, data.pin_data, q, v, tau)
        return data.a  # a view of pin_data.ddq, which both algorithms fill

    def calc_diff(self, data: ContactDynamicsData, q: np.ndarray, v: np.ndarray, tau: np.ndarray) -> None:
        """Derivatives of ``a`` and ``lam`` w.r.t. q (tangent), v and tau; ``calc`` was called at the same point.

        The results land in Pinocchio's buffers, which ``data.da_dq`` ... ``data.dlam_dtau`` view.
        """
        if self.nc:
            pin.computeConstraintDynamicsDerivatives(
                self.model, data.pin_data, data.constraint_models, data.constraint_datas, self.prox_settings
            )
        else:
            pin.computeABADerivatives(self.model, data.pin_data, q, v, tau)
