"""A linear-quadratic :class:`ActionModel` (tests, examples, benchmarks).

Running knot: ``x+ = A x + B u + c`` and
``cost = 0.5 xᵀQx + 0.5 uᵀRu + xᵀN u + qᵀx + rᵀu``. Terminal knot (``nu = 0``
or called with ``u=None``): ``cost = 0.5 xᵀQx + qᵀx``.
"""

from __future__ import annotations

import numpy as np

from ..errors import InvalidInputError
from ..state import StateVector
from .action import ActionData, ActionModel


class ActionModelLQ(ActionModel):
    """Linear dynamics and a quadratic cost on a Euclidean state."""

    def __init__(
        self,
        A: np.ndarray,  # noqa: N803
        B: np.ndarray,  # noqa: N803
        Q: np.ndarray,  # noqa: N803
        R: np.ndarray,  # noqa: N803
        N: np.ndarray | None = None,  # noqa: N803
        c: np.ndarray | None = None,
        q: np.ndarray | None = None,
        r: np.ndarray | None = None,
        u_lb: np.ndarray | None = None,
        u_ub: np.ndarray | None = None,
    ) -> None:
        A = np.atleast_2d(np.asarray(A, dtype=float))  # noqa: N806
        nx = A.shape[0]
        B = np.asarray(B, dtype=float)  # noqa: N806
        B = B.reshape(nx, 1) if B.ndim == 1 else B  # noqa: N806
        nu = B.shape[1]
        if A.shape != (nx, nx) or B.shape[0] != nx:
            raise InvalidInputError(f"A must be square and B have as many rows, got {A.shape} and {B.shape}")
        super().__init__(StateVector(nx), nu, u_lb, u_ub)
        self.A, self.B = A, B
        self.Q = np.asarray(Q, dtype=float).reshape(nx, nx)
        self.R = np.asarray(R, dtype=float).reshape(nu, nu)
        self.N = np.zeros((nx, nu)) if N is None else np.asarray(N, dtype=float).reshape(nx, nu)
        self.c = np.zeros(nx) if c is None else np.asarray(c, dtype=float).reshape(nx)
        self.q = np.zeros(nx) if q is None else np.asarray(q, dtype=float).reshape(nx)
        self.r = np.zeros(nu) if r is None else np.asarray(r, dtype=float).reshape(nu)

    @classmethod
    def terminal(cls, Q: np.ndarray, q: np.ndarray | None = None) -> ActionModelLQ:  # noqa: N803
        """A terminal knot ``0.5 xᵀQx + qᵀx`` (identity dynamics, nu = 0)."""
        nx = np.asarray(Q).shape[0]
        return cls(np.eye(nx), np.zeros((nx, 0)), Q, np.zeros((0, 0)), q=q)

    @classmethod
    def random(
        cls, nx: int, nu: int, rng: np.random.Generator, *, cross: bool = True, drift: bool = True, u_bound: float | None = None
    ) -> ActionModelLQ:
        """A random well-posed knot: stable-ish A, PD Hessian [[Q, N], [Nᵀ, R]]."""
        A = np.eye(nx) + 0.1 * rng.standard_normal((nx, nx))  # noqa: N806
        B = rng.standard_normal((nx, nu))  # noqa: N806
        M = rng.standard_normal((nx + nu, nx + nu))  # noqa: N806
        H = 0.1 * M @ M.T / (nx + nu) + 0.1 * np.eye(nx + nu)  # noqa: N806
        if not cross:
            H[:nx, nx:] = H[nx:, :nx] = 0.0
        c = 0.1 * rng.standard_normal(nx) if drift else None
        ub = None if u_bound is None else np.full(nu, u_bound)
        lb = None if u_bound is None else -ub
        return cls(A, B, H[:nx, :nx], H[nx:, nx:], H[:nx, nx:], c=c, q=rng.standard_normal(nx), r=rng.standard_normal(nu), u_lb=lb, u_ub=ub)

    def calc(self, data: ActionData, x: np.ndarray, u: np.ndarray | None = None) -> None:
        Qx = self.Q @ x  # noqa: N806
        if u is None or self.nu == 0:
            data.xnext[:] = x
            data.cost = float(0.5 * x @ Qx + self.q @ x)
            return
        data.xnext[:] = self.A @ x + self.B @ u + self.c
        data.cost = float(0.5 * x @ Qx + 0.5 * u @ (self.R @ u) + x @ (self.N @ u) + self.q @ x + self.r @ u)

    def calc_diff(self, data: ActionData, x: np.ndarray, u: np.ndarray | None = None) -> None:
        data.Lxx[:] = self.Q
        if u is None or self.nu == 0:
            data.Lx[:] = self.Q @ x + self.q
            return
        data.Lx[:] = self.Q @ x + self.N @ u + self.q
        data.Lu[:] = self.R @ u + self.N.T @ x + self.r
        data.Luu[:] = self.R
        data.Lxu[:] = self.N
        data.Fx[:] = self.A
        data.Fu[:] = self.B
