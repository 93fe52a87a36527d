"""Ours, not the paper's: classical chaos-control baselines to compare the learned controllers with.

The paper (Sec. I) contrasts its model-free method with two classical ones: the OGY method of Ott,
Grebogi and Yorke (1990), which needs the fixed point and the local dynamics, and delayed feedback
control (Pyragas 1992), which needs a model to choose its gain. This module builds both for any
:class:`~chaos_naf.systems.ControlledMap`:

* :func:`linearize` — the local model from evaluating the map at chosen states around a known
  fixed point (this needs the model, or a simulator of it: ground truth for the book);
* :func:`identify_affine_model` — the model-free counterpart: an affine model fitted to observed
  transitions of the black-box plant near the estimated fixed point;
* :func:`dlqr_gain` — the discrete LQR gain of a linear model;
* :class:`OGYController` and :class:`DelayedFeedbackController` — the two control laws
  (:class:`~chaos_naf.paper.evaluation.ControlLaw` objects, run by
  :func:`~chaos_naf.paper.evaluation.closed_loop`; many side by side: :mod:`chaos_naf.ours.bank`);
* :func:`dfc_spectral_radius` — the spectral radius of the linearised delayed-feedback loop.

Every function reads the plant only through :meth:`ControlledMap.step`.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
from numpy.typing import ArrayLike

from ..paper.region import BoxRegion
from ..paper.systems import ControlledMap
from ..base.validation import check_positive, check_states, check_vector

__all__ = ["linearize", "identify_affine_model", "dlqr_gain", "OGYController", "DelayedFeedbackController",
           "as_gain", "dfc_eigenvalues", "dfc_rest_radius", "dfc_spectral_radius"]


# ------------------------------------------------------------------------------------- checks
def as_gain(K: ArrayLike, m: int | None = None, n: int | None = None) -> np.ndarray:
    """A gain as a finite float array of shape (m, n); a vector is one input (m = 1)."""
    K = np.asarray(K, dtype=float)
    if K.ndim == 1:
        K = K[None, :]
    if K.ndim != 2 or (m is not None and K.shape[0] != m) or (n is not None and K.shape[1] != n):
        raise ValueError(f"a gain must have shape ({m or 'm'}, {n or 'n'}); got {K.shape}")
    if not np.all(np.isfinite(K)):
        raise ValueError("a gain must be finite")
    return K


# ------------------------------------------------------------------------------------- models
def linearize(system: ControlledMap, point: ArrayLike, u0: ArrayLike = 0.0,
              h: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Central finite differences of the map at ``(point, u0)``, using only ``system.step``:

    ``A_ij = (F_i(x* + h e_j, u0) - F_i(x* - h e_j, u0)) / 2h``,
    ``B_ij = (F_i(x*, u0 + h e_j) - F_i(x*, u0 - h e_j)) / 2h``,

    the matrices of the local model ``x_{k+1} - F(x*, u0) ≈ A (x_k - x*) + B (u_k - u0)`` that the
    OGY method (Ott, Grebogi & Yorke 1990) is built on. Error O(h^2) plus rounding O(eps / h).
    Returns ``(A (n, n), B (n, m))``. Evaluating the map at chosen states is a use of the model (or
    of a simulator), which the paper's model-free method avoids.
    """
    n, m = system.state_dim, system.input_dim
    x = check_vector("point", point, n)
    u = check_vector("u0", u0, m)
    h = check_positive("h", h)
    eye_n, eye_m = np.eye(n), np.eye(m)
    states = np.concatenate([x + h * eye_n, x - h * eye_n, np.tile(x, (2 * m, 1))])
    inputs = np.concatenate([np.tile(u, (2 * n, 1)), u + h * eye_m, u - h * eye_m])
    out = system.step(states, inputs)
    A = (out[:n] - out[n:2 * n]).T / (2 * h)
    B = (out[2 * n:2 * n + m] - out[2 * n + m:]).T / (2 * h)
    return A, B


def identify_affine_model(system: ControlledMap, center: ArrayLike, radius: float, n_samples: int, input_scale: float,
                          rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Model-free system identification near ``center`` (ours): observe ``n_samples`` transitions
    ``x -> x' = F(x, u)`` of the black-box plant from states drawn uniformly in the box
    ``||x - center||_inf <= radius`` with small random inputs ``u ~ U(-input_scale, input_scale)``,
    and fit the affine model

    ``x' - center = A (x - center) + B u + c``

    by least squares, ``[A B c] = argmin sum_l ||x'_l - center - A (x_l - center) - B u_l - c||^2``.
    Returns ``(A (n, n), B (n, m), c (n,))``.

    Drawing the states in the box stands for an experimenter who places the state there, or waits
    until the chaotic orbit passes near ``center`` (it does: that is how Eq. (2) finds the fixed
    point) and then applies a small test input; only ``system.step`` is called.
    """
    n, m = system.state_dim, system.input_dim
    center = check_vector("center", center, n)
    radius = check_positive("radius", radius)
    input_scale = check_positive("input_scale", input_scale)
    if not isinstance(n_samples, (int, np.integer)) or isinstance(n_samples, bool) or n_samples < n + m + 1:
        raise ValueError(f"n_samples must be an integer >= n + m + 1 = {n + m + 1} (the unknowns per row); "
                         f"got {n_samples!r}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy Generator; got {type(rng).__name__}")
    x = center + rng.uniform(-radius, radius, size=(int(n_samples), n))
    u = rng.uniform(-input_scale, input_scale, size=(int(n_samples), m))
    x_next = system.step(x, u)
    design = np.column_stack([x - center, u, np.ones(len(x))])
    theta, *_ = np.linalg.lstsq(design, x_next - center, rcond=None)
    return theta[:n].T.copy(), theta[n:n + m].T.copy(), theta[n + m].copy()


def _system_matrices(A, B):
    """``A`` (n, n) and ``B`` (n, m) as float arrays (a 1-D ``B`` is one input column)."""
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    if B.ndim == 1:
        B = B[:, None]
    if A.ndim != 2 or A.shape[0] != A.shape[1] or B.ndim != 2 or B.shape[0] != A.shape[0]:
        raise ValueError(f"A must be (n, n) and B (n, m); got {A.shape} and {B.shape}")
    return A, B


def dlqr_gain(A: ArrayLike, B: ArrayLike, Q: ArrayLike | None = None, R: ArrayLike | None = None) -> np.ndarray:
    """The discrete LQR gain for ``x_{k+1} = A x_k + B u_k`` and the cost ``sum x^T Q x + u^T R u``:

    ``K = (R + B^T P B)^{-1} B^T P A`` with ``P`` the stabilising solution of the discrete algebraic
    Riccati equation ``P = A^T P A - A^T P B (R + B^T P B)^{-1} B^T P A + Q``
    (:func:`scipy.linalg.solve_discrete_are`); the control is ``u = -K (x - x*)``. ``Q`` defaults to
    the identity, ``R`` to 1 (a scalar is ``R`` times the identity). Returns K of shape (m, n).
    Raises ValueError where (A, B) is not stabilisable or the weights are not valid.
    """
    from scipy.linalg import solve_discrete_are

    A, B = _system_matrices(A, B)
    n, m = B.shape
    Q = np.eye(n) if Q is None else np.asarray(Q, dtype=float) * (np.eye(n) if np.ndim(Q) == 0 else 1.0)
    R = np.eye(m) if R is None else np.asarray(R, dtype=float) * (np.eye(m) if np.ndim(R) == 0 else 1.0)
    if Q.shape != (n, n) or R.shape != (m, m):
        raise ValueError(f"Q must be ({n}, {n}) and R ({m}, {m}); got {Q.shape} and {R.shape}")
    for name, array in (("A", A), ("B", B), ("Q", Q), ("R", R)):
        if not np.all(np.isfinite(array)):
            raise ValueError(f"{name} must be finite")
    if not np.allclose(Q, Q.T) or np.linalg.eigvalsh((Q + Q.T) / 2).min() < -1e-12:
        raise ValueError("Q must be symmetric positive semidefinite")
    if not np.allclose(R, R.T) or np.linalg.eigvalsh((R + R.T) / 2).min() <= 0:
        raise ValueError("R must be symmetric positive definite")
    try:
        P = solve_discrete_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as error:
        raise ValueError(f"no stabilising LQR solution for this (A, B): {error}") from error
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    if not np.all(np.isfinite(K)) or np.abs(np.linalg.eigvals(A - B @ K)).max() >= 1:
        raise ValueError("the LQR gain does not stabilise (A, B): the pair is not stabilisable")
    return K


def dfc_eigenvalues(A: ArrayLike, B: ArrayLike, K: ArrayLike) -> np.ndarray:
    """Eigenvalues of the linearised delayed-feedback loop (Pyragas 1992, for maps).

    With ``e_k = x_k - x*`` and ``u_k = K (x_{k-1} - x_k)``, the loop ``e_{k+1} = A e_k + B u_k`` is,
    on the augmented state ``[e_k, e_{k-1}]``,

    ``[e_{k+1}; e_k] = [[A - B K, B K], [I, 0]] [e_k; e_{k-1}]``.

    A constant mode ``e_k = e_{k-1} = v`` with ``A v = v`` is an eigenvector of this matrix with
    eigenvalue 1 for every K (the difference ``x_{k-1} - x_k`` vanishes on it), so where A has an
    eigenvalue 1 no gain moves it. Returns the 2n eigenvalues (complex).
    """
    A, B = _system_matrices(A, B)
    n, m = B.shape
    K = as_gain(K, m, n)
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
        raise ValueError("A and B must be finite")
    BK = B @ K
    return np.linalg.eigvals(np.block([[A - BK, BK], [np.eye(n), np.zeros((n, n))]]))


def dfc_spectral_radius(A: ArrayLike, B: ArrayLike, K: ArrayLike) -> float:
    """Spectral radius of the linearised delayed-feedback loop (:func:`dfc_eigenvalues`): never
    below 1 where A has an eigenvalue 1."""
    return float(np.abs(dfc_eigenvalues(A, B, K)).max())


def dfc_rest_radius(A: ArrayLike, B: ArrayLike, K: ArrayLike) -> float:
    """The largest modulus of the delayed-feedback loop's eigenvalues other than the one closest to
    1 (:func:`dfc_eigenvalues`): what a gain can still place, where the constant mode stays at 1."""
    values = dfc_eigenvalues(A, B, K)
    return float(np.abs(np.delete(values, np.argmin(np.abs(values - 1)))).max())


# --------------------------------------------------------------------------------- controllers
class OGYController:
    """The OGY control law (Ott, Grebogi & Yorke 1990) as linear state feedback near the target:

    ``u = clip(-K (x - x*), -u_max, u_max)`` where ``||x - x*||_inf < radius``, else ``u = 0``.

    OGY wait for the chaotic orbit to come close to the fixed point and only then apply small
    perturbations computed from the local linear model; outside the small neighbourhood they do
    nothing. ``K`` has shape (m, n) (a vector is one input); ``u_max`` defaults to 2, the range of
    the NAF's ``mu = 2 tanh(·)``. Calling it on states (N, n) gives inputs (N, m).
    """

    stateful = False

    def __init__(self, K: ArrayLike, target: ArrayLike, radius: float, u_max: float = 2.0):
        self.K = as_gain(K)
        self.input_dim, self.state_dim = self.K.shape
        self.target = check_vector("target", target, self.state_dim)
        self.radius = check_positive("radius", radius)
        self.u_max = check_positive("u_max", u_max, allow_inf=True)

    def reset(self, x0: ArrayLike) -> None:
        """Nothing to forget: the input depends on the current state only."""

    def __call__(self, x: ArrayLike) -> np.ndarray:
        x = check_states(x, self.state_dim)
        size = np.abs(x[:, 0] - self.target[0])
        for i in range(1, self.state_dim):
            np.maximum(size, np.abs(x[:, i] - self.target[i]), out=size)
        with np.errstate(invalid="ignore"):
            near = np.flatnonzero(size < self.radius)
        u = np.zeros((len(x), self.input_dim))
        if len(near):
            u[near] = np.clip(-(x[near] - self.target) @ self.K.T, -self.u_max, self.u_max)
        return u

    def __repr__(self) -> str:
        return (f"OGYController(K={self.K.tolist()}, target={self.target.tolist()}, radius={self.radius}, "
                f"u_max={self.u_max})")


class DelayedFeedbackController:
    """Delayed feedback control (Pyragas 1992) for maps, with a delay of one step:

    ``u_k = clip(K (x_{k-1} - x_k), -u_max, u_max)`` inside ``region`` (D, as the NAF), else 0.

    The difference vanishes on any fixed point, so the control needs no knowledge of where the
    fixed point is; the gain is what a model is needed for. The controller is stateful (it keeps
    ``x_{k-1}``): call :meth:`reset` with the starts, then call it once per step on the current
    states (N, n) to get inputs (N, m). Without a reset the first call sets ``x_{k-1} = x_k``
    (u = 0). ``region=None`` applies the control everywhere.
    """

    stateful = True

    def __init__(self, K: ArrayLike, region: BoxRegion | None = None, u_max: float = 2.0):
        self.K = as_gain(K)
        self.input_dim, self.state_dim = self.K.shape
        if region is not None and not isinstance(region, BoxRegion):
            raise ValueError(f"region must be a BoxRegion or None; got {type(region).__name__}")
        if region is not None and region.dim != self.state_dim:
            raise ValueError(f"the region has {region.dim} dimensions, the gain {self.state_dim}")
        self.region = region
        self.u_max = check_positive("u_max", u_max, allow_inf=True)
        self._previous: np.ndarray | None = None

    def reset(self, x0: ArrayLike) -> None:
        """Forget the past: the next call sees ``x_{k-1} = x0`` (its input is then 0 at x0)."""
        self._previous = check_states(x0, self.state_dim).copy()

    def __call__(self, x: ArrayLike) -> np.ndarray:
        x = check_states(x, self.state_dim)
        previous = x if self._previous is None else self._previous
        if previous.shape != x.shape:
            raise ValueError(f"states of shape {x.shape} after a reset with shape {previous.shape}")
        u = np.clip((previous - x) @ self.K.T, -self.u_max, self.u_max)
        if self.region is not None:
            u[~self.region.contains(x)] = 0.0
        u[~np.isfinite(u)] = 0.0
        self._previous = x.copy()
        return u

    def __repr__(self) -> str:
        return f"DelayedFeedbackController(K={self.K.tolist()}, region={self.region}, u_max={self.u_max})"
