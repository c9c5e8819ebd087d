"""Uniform cubic B-splines on R^3 and cumulative cubic B-splines on SO(3), with analytic derivatives.

Both halves of :class:`RigidSpline` share one knot grid and one basis, so the pose is C2 in time
(position, velocity, acceleration, orientation, angular velocity and angular acceleration are all
continuous), which is what a simulated IMU needs.

Knots: control point ``k`` belongs to time ``t0 + (k - 1) dt``; segment ``i`` covers
``[t0 + i dt, t0 + (i + 1) dt)`` with local time ``u in [0, 1)`` and blends control points
``i .. i + 3``.  ``n`` control points therefore cover ``n - 3`` segments.  A B-spline approximates
(does not interpolate) its control points: at a knot it is ``(c_{k-1} + 4 c_k + c_{k+1}) / 6``.

Cumulative form (Kim et al. 1995; Sommer et al. 2020, "Efficient derivative computation for
cumulative B-splines on Lie groups"), with ``b_j(u)`` the cumulative basis below:

    p(u) = c_i + sum_j b_j(u) (c_{i+j} - c_{i+j-1})
    R(u) = R_i prod_j Exp(b_j(u) d_j),    d_j = Log(R_{i+j-1}^T R_{i+j}),    j = 1, 2, 3

The SO(3) product is differentiated factor by factor: each ``Exp(b_j d_j)`` turns about a fixed
axis, so its derivative is itself times ``[b_j' d_j]_x`` and the body angular velocity obeys
``w_j = A_j^T w_{j-1} + b_j' d_j`` with ``A_j = Exp(b_j d_j)`` (no SO(3) Jacobians needed).
Everything is float64.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from jaxtyping import Float
from scipy.spatial.transform import Rotation

from kltnet_jax.geometry import rotation_from_axis_angle

# Rows: cumulative basis functions b_0..b_3 as polynomials in u (columns: 1, u, u^2, u^3).
_CUMULATIVE = (
    np.array(
        [
            [6.0, 0.0, 0.0, 0.0],
            [5.0, 3.0, -3.0, 1.0],
            [1.0, 3.0, 3.0, -2.0],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )
    / 6.0
)


def cumulative_basis(u: Float[np.ndarray, " N"]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(b, db/du, d2b/du2)``, each ``(N, 4)``: the uniform cubic cumulative basis at ``u in [0, 1]``."""
    u = np.asarray(u, np.float64)[:, None]
    one, zero = np.ones_like(u), np.zeros_like(u)
    powers = np.concatenate([one, u, u**2, u**3], -1)
    d1 = np.concatenate([zero, one, 2 * u, 3 * u**2], -1)
    d2 = np.concatenate([zero, zero, 2 * one, 6 * u], -1)
    return powers @ _CUMULATIVE.T, d1 @ _CUMULATIVE.T, d2 @ _CUMULATIVE.T


def so3_log(R: Float[np.ndarray, "... 3 3"]) -> Float[np.ndarray, "... 3"]:
    """Rotation vectors of ``R`` (robust up to and at pi)."""
    R = np.asarray(R, np.float64)
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


def _skew(w: np.ndarray) -> np.ndarray:
    z = np.zeros_like(w[..., 0])
    return np.stack(
        [
            np.stack([z, -w[..., 2], w[..., 1]], -1),
            np.stack([w[..., 2], z, -w[..., 0]], -1),
            np.stack([-w[..., 1], w[..., 0], z], -1),
        ],
        -2,
    )


@dataclasses.dataclass(frozen=True)
class SplineState:
    """A rigid body's state along a :class:`RigidSpline` at ``N`` times (all float64)."""

    R_world_body: Float[np.ndarray, "N 3 3"]
    """Orientation (body-to-world)."""
    p_world: Float[np.ndarray, "N 3"]
    """Position of the body origin in the world."""
    omega_body: Float[np.ndarray, "N 3"]
    """Angular velocity in the body frame (rad/s): ``R^T dR/dt = [omega]_x``."""
    v_world: Float[np.ndarray, "N 3"]
    """Velocity in the world frame (m/s)."""
    a_world: Float[np.ndarray, "N 3"]
    """Acceleration in the world frame (m/s^2), gravity not included."""


@dataclasses.dataclass(frozen=True)
class RigidSpline:
    """A C2 pose trajectory ``T_world_body(t)``: cubic B-spline positions, cumulative B-spline rotations.

    Build it with :func:`rigid_spline`, which precomputes ``rot_deltas``.
    """

    t0: float
    """Start of the first segment (seconds)."""
    dt: float
    """Knot spacing (seconds)."""
    rotations: Float[np.ndarray, "n 3 3"]
    """Control rotations ``R_world_body``."""
    positions: Float[np.ndarray, "n 3"]
    """Control positions (world)."""
    rot_deltas: Float[np.ndarray, "n-1 3"]
    """``Log(R_k^T R_{k+1})`` of consecutive control rotations."""

    @property
    def segments(self) -> int:
        return len(self.positions) - 3

    @property
    def t_end(self) -> float:
        """End of the last segment (seconds); the spline is defined on ``[t0, t_end]``."""
        return self.t0 + self.segments * self.dt

    def _locate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = (np.asarray(t, np.float64) - self.t0) / self.dt
        if np.any(s < -1e-9) or np.any(s > self.segments + 1e-9):
            raise ValueError(f"times outside the spline's range [{self.t0}, {self.t_end}] s")
        i = np.clip(np.floor(s).astype(np.int64), 0, self.segments - 1)
        return i, np.clip(s - i, 0.0, 1.0)

    def evaluate(self, t: Float[np.ndarray, " N"]) -> SplineState:
        """Pose, body angular velocity, world velocity and acceleration at times ``t (N,)`` seconds."""
        t = np.atleast_1d(np.asarray(t, np.float64))
        i, u = self._locate(t)
        b, db, ddb = cumulative_basis(u)
        R = self.rotations[i]
        omega = np.zeros((len(t), 3))
        for j in (1, 2, 3):
            d = self.rot_deltas[i + j - 1]
            A = rotation_from_axis_angle(b[:, j, None] * d)
            R = R @ A
            omega = np.einsum("nji,nj->ni", A, omega) + db[:, j, None] * d
        dc = np.stack([self.positions[i + j] - self.positions[i + j - 1] for j in (1, 2, 3)], 1)  # (N, 3, 3)
        p = self.positions[i] + np.einsum("nj,njk->nk", b[:, 1:], dc)
        v = np.einsum("nj,njk->nk", db[:, 1:], dc) / self.dt
        a = np.einsum("nj,njk->nk", ddb[:, 1:], dc) / self.dt**2
        return SplineState(R, p, omega / self.dt, v, a)

    def poses(self, t: Float[np.ndarray, " N"]) -> Float[np.ndarray, "N 4 4"]:
        """``T_world_body (N, 4, 4)`` at times ``t`` seconds."""
        s = self.evaluate(t)
        T = np.tile(np.eye(4), (len(s.p_world), 1, 1))
        T[:, :3, :3], T[:, :3, 3] = s.R_world_body, s.p_world
        return T


def rigid_spline(
    t0: float, dt: float, rotations: Float[np.ndarray, "n 3 3"], positions: Float[np.ndarray, "n 3"]
) -> RigidSpline:
    """A :class:`RigidSpline` from ``n >= 4`` control poses (control ``k`` at time ``t0 + (k - 1) dt``)."""
    rotations = np.asarray(rotations, np.float64)
    positions = np.asarray(positions, np.float64)
    if len(positions) < 4 or rotations.shape != (len(positions), 3, 3) or dt <= 0:
        raise ValueError(f"need >= 4 control poses and dt > 0, got {rotations.shape}, {positions.shape}, dt={dt}")
    deltas = so3_log(np.einsum("nji,njk->nik", rotations[:-1], rotations[1:]))
    return RigidSpline(float(t0), float(dt), rotations, positions, deltas)


def extend_controls(
    rotations: Float[np.ndarray, "n 3 3"], positions: Float[np.ndarray, "n 3"]
) -> tuple[np.ndarray, np.ndarray]:
    """Add one control pose before the first and after the last, continuing the end motion.

    Positions extrapolate linearly (``2 c_0 - c_1``) and rotations by the same relative turn
    (``R_0 R_1^T R_0``), so a spline over poses sampled at its knots covers their whole time range
    without slowing down at the ends.
    """
    R, p = np.asarray(rotations, np.float64), np.asarray(positions, np.float64)
    R_first = R[0] @ R[1].T @ R[0]
    R_last = R[-1] @ R[-2].T @ R[-1]
    p_first, p_last = 2 * p[0] - p[1], 2 * p[-1] - p[-2]
    return (np.concatenate([R_first[None], R, R_last[None]]), np.concatenate([p_first[None], p, p_last[None]]))
