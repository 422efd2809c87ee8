"""Section V-D: the error functions with other parametrisations of the error vector and the increment.

Each variant is an :class:`ErrorFunction` with the interface of the modules
:mod:`pgo_chordal.core.standard_error` / :mod:`pgo_chordal.core.chordal_error` (``NAME``, ``DIM``,
``residuals``, ``linearize``, ``retract``, all batched over edges) plus ``information(graph,
epsilon)``: the information matrix of *its* error vector. :class:`pgo_chordal.core.solver.Optimizer`
takes one through its ``error_module`` argument. The two originals are in :data:`VARIANTS` too,
under their solver names (they run through the solver's own paths).

=============================  ===================================  ===========================================
name                           error vector                         increment ``dx = (dt, d_rot)``
=============================  ===================================  ===========================================
``chordal`` (the paper)        ``flatten(X_i^-1 X_j) - flatten(Z)``  Euler ``(roll, pitch, yaw)``, left
``chordal-quat-inc``           same                                 quaternion vector ``dq``, left:
                                                                    ``X <- v2t_quat(dx) X`` (re-orthonormalised)
``standard`` (g2o)             ``t2v_quat(Z^-1 X_i^-1 X_j)``        quaternion vector ``dq``, right
``standard-euler-inc``         same                                 Euler, right: ``X <- X ev2t(dx)``
``standard-euler-err``         ``(t, roll, pitch, yaw)`` of         quaternion vector ``dq``, right
                               ``E = Z^-1 X_i^-1 X_j``
``standard-euler-err-inc``     same                                 Euler, right
=============================  ===================================  ===========================================

Jacobians at ``dx = 0``. A quaternion-vector increment ``dq`` is the rotation ``I + 2 [dq]_x`` to
first order, an Euler one ``I + [d_rpy]_x``: so a quaternion-increment column is twice the
Euler-increment column of the same error, which is how ``chordal-quat-inc`` and
``standard-euler-inc`` reuse the originals' Jacobians. For the Euler error vector, with
``rpy = rpy(R_E)`` and ``R = Rz Ry Rx``, a body-frame rotation ``w`` (``R_E <- R_E exp(w)``) moves
the angles by ``d rpy = B(rpy)^-1 w`` with ``B^-1 = [[1, sr tp, cr tp], [0, cr, -sr], [0, sr/cp,
cr/cp]]`` (``s/c/t`` = sin/cos/tan of roll ``r`` and pitch ``p``). A right increment of ``X_j`` is
a body-frame rotation of ``E``; a right increment of ``X_i`` gives ``E <- (Z^-1 dX_i^-1 Z) E``,
the body-frame rotation ``-R_E^T R_Z^T w``. Translation rows are the standard error's.

Information of the Euler error vector: at ``E = I`` the rotation part is
``rpy ~ 2 q_v`` (both ~ the rotation vector), so with ``S = diag(1,1,1,1/2,1/2,1/2)``,
``e_quat = S e_euler`` to first order and ``Omega_euler = S Omega S``: the same chi2 for small
errors. Every variant is finally scored with the standard chi2 by the solver (the paper's
reprojected chi2), whatever it optimises.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pgo_chordal.core import chordal_error, se3, standard_error
from pgo_chordal.core.accel import project_information_12d
from pgo_chordal.core.graph import PoseGraph

__all__ = ["VARIANTS", "ErrorFunction", "euler_rate_from_body_rate", "variant"]

_QUAT_INCREMENT_SCALE = 2.0  # d rotation / d dq at dq = 0, relative to an Euler increment
_EULER_TO_QUAT_ERROR = np.array([1.0, 1.0, 1.0, 0.5, 0.5, 0.5])  # e_quat ~ S e_euler at E = I


@dataclass(frozen=True)
class ErrorFunction:
    """An error function with the interface of :mod:`pgo_chordal.core.standard_error` (module-like attributes)."""

    NAME: str
    DIM: int
    residuals: Callable
    linearize: Callable
    retract: Callable
    information: Callable[[PoseGraph, float], np.ndarray]
    description: str = ""


# --------------------------------------------------------------------------- shared pieces
def _chordal_information(graph: PoseGraph, epsilon: float) -> np.ndarray:
    return project_information_12d(graph.measurement_rotations, graph.measurement_translations,
                                   graph.information, epsilon=epsilon)


def _standard_information(graph: PoseGraph, epsilon: float) -> np.ndarray:
    return graph.information


def _euler_information(graph: PoseGraph, epsilon: float) -> np.ndarray:
    S = _EULER_TO_QUAT_ERROR
    return graph.information * S[:, None] * S[None, :]


def euler_rate_from_body_rate(rpy: np.ndarray) -> np.ndarray:
    """``B(rpy)^-1`` ``(..., 3, 3)``: ``d rpy = B^-1 w`` for ``R(rpy) <- R(rpy) exp(w)``, ``R = Rz Ry Rx``."""
    roll, pitch = rpy[..., 0], rpy[..., 1]
    sr, cr = np.sin(roll), np.cos(roll)
    cp, tp = np.cos(pitch), np.tan(pitch)
    out = np.zeros(rpy.shape[:-1] + (3, 3))
    out[..., 0, 0] = 1.0
    out[..., 0, 1] = sr * tp
    out[..., 0, 2] = cr * tp
    out[..., 1, 1] = cr
    out[..., 1, 2] = -sr
    out[..., 2, 1] = sr / cp
    out[..., 2, 2] = cr / cp
    return out


def _scale_rotation_columns(J: np.ndarray, factor: float) -> np.ndarray:
    J = J.copy()
    J[..., 3:] *= factor
    return J


# --------------------------------------------------------------------------- chordal, quaternion increments
def _chordal_quat_linearize(Ri, ti, Rj, tj, ZR, Zt):
    e, J = chordal_error.linearize_single(Ri, ti, Rj, tj, ZR, Zt)
    J = _scale_rotation_columns(J, _QUAT_INCREMENT_SCALE)
    return e, -J, J


def _left_quat_retract(R, t, dx):
    """``X <- v2t_quat(dx) X``, rotation projected back onto SO(3)."""
    dR, dt = se3.v2t_quat(dx)
    return se3.project_to_so3(dR @ R), np.einsum("...ij,...j->...i", dR, t) + dt


# --------------------------------------------------------------------------- standard, Euler increments
def _standard_euler_inc_linearize(Ri, ti, Rj, tj, ZR, Zt):
    e, Ji, Jj = standard_error.linearize(Ri, ti, Rj, tj, ZR, Zt)
    half = 1.0 / _QUAT_INCREMENT_SCALE
    return e, _scale_rotation_columns(Ji, half), _scale_rotation_columns(Jj, half)


def _right_euler_retract(R, t, dx):
    """``X <- X ev2t(dx)``."""
    dR, dt = se3.ev2t(dx)
    return R @ dR, t + np.einsum("...ij,...j->...i", R, dt)


# --------------------------------------------------------------------------- Euler error vector
def _euler_error_parts(Ri, ti, Rj, tj, ZR, Zt):
    RA, tA = se3.relative(Ri, ti, Rj, tj)
    ZRt = np.swapaxes(ZR, -1, -2)
    RE = ZRt @ RA
    tE = np.einsum("...ij,...j->...i", ZRt, tA - Zt)
    return tA, RE, tE, se3.rotmat_to_euler(RE)


def _euler_error_residuals(Ri, ti, Rj, tj, ZR, Zt) -> np.ndarray:
    """``(t_E, roll, pitch, yaw)`` of ``E = Z^-1 X_i^-1 X_j``, shape ``(M, 6)``."""
    _, _, tE, rpy = _euler_error_parts(Ri, ti, Rj, tj, ZR, Zt)
    return np.concatenate([tE, rpy], axis=-1)


def _euler_error_linearize_with(rotation_scale: float):
    """Jacobians of the Euler error for right increments whose rotation is ``I + rotation_scale [d]_x``."""

    def linearize(Ri, ti, Rj, tj, ZR, Zt):
        tA, RE, tE, rpy = _euler_error_parts(Ri, ti, Rj, tj, ZR, Zt)
        e = np.concatenate([tE, rpy], axis=-1)
        ZRt = np.swapaxes(ZR, -1, -2)
        Binv = euler_rate_from_body_rate(rpy)
        batch = e.shape[:-1]
        Jj = np.zeros(batch + (6, 6))
        Jj[..., :3, :3] = RE
        Jj[..., 3:, 3:] = rotation_scale * Binv
        Ji = np.zeros(batch + (6, 6))
        Ji[..., :3, :3] = -ZRt
        Ji[..., :3, 3:] = rotation_scale * (ZRt @ se3.skew(tA))
        Ji[..., 3:, 3:] = -rotation_scale * (Binv @ np.swapaxes(RE, -1, -2) @ ZRt)
        return e, Ji, Jj

    return linearize


# --------------------------------------------------------------------------- registry
CHORDAL = ErrorFunction("chordal", 12, chordal_error.residuals, chordal_error.linearize, chordal_error.retract,
                        _chordal_information, "chordal error, Euler increments (the paper)")
CHORDAL_QUAT_INC = ErrorFunction("chordal-quat-inc", 12, chordal_error.residuals, _chordal_quat_linearize,
                                 _left_quat_retract, _chordal_information,
                                 "chordal error, quaternion increments")
STANDARD = ErrorFunction("standard", 6, standard_error.residuals, standard_error.linearize, standard_error.retract,
                         _standard_information, "quaternion error, quaternion increments (g2o)")
STANDARD_EULER_INC = ErrorFunction("standard-euler-inc", 6, standard_error.residuals, _standard_euler_inc_linearize,
                                   _right_euler_retract, _standard_information,
                                   "quaternion error, Euler increments")
STANDARD_EULER_ERR = ErrorFunction("standard-euler-err", 6, _euler_error_residuals,
                                   _euler_error_linearize_with(_QUAT_INCREMENT_SCALE), standard_error.retract,
                                   _euler_information, "Euler error, quaternion increments")
STANDARD_EULER_ERR_INC = ErrorFunction("standard-euler-err-inc", 6, _euler_error_residuals,
                                       _euler_error_linearize_with(1.0), _right_euler_retract, _euler_information,
                                       "Euler error, Euler increments")

VARIANTS: dict[str, ErrorFunction] = {
    f.NAME: f for f in (CHORDAL, CHORDAL_QUAT_INC, STANDARD, STANDARD_EULER_INC, STANDARD_EULER_ERR,
                        STANDARD_EULER_ERR_INC)
}
"""Every error function of the V-D comparison, by name."""

SOLVER_NATIVE = ("chordal", "standard")
"""Variants the solver runs through its own code paths (no ``error_module``)."""


def variant(name: str) -> ErrorFunction:
    """The error function ``name`` (a key of :data:`VARIANTS`)."""
    try:
        return VARIANTS[name]
    except KeyError:
        raise KeyError(f"unknown error function {name!r}; known: {', '.join(VARIANTS)}") from None
