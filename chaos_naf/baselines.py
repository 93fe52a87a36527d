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
* :class:`OGYController` and :class:`DelayedFeedbackController` — the two control laws;
* :class:`ControllerBank` — E controllers run side by side on E blocks of starts (batched);
* :func:`closed_loop` — the closed loop from a batch of starts, with the metrics of the book;
* :func:`dfc_spectral_radius` — the spectral radius of the linearised delayed-feedback loop.

Every function reads the plant only through :meth:`ControlledMap.step`.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from .region import BoxRegion
from .systems import ControlledMap

__all__ = ["linearize", "identify_affine_model", "dlqr_gain", "OGYController", "DelayedFeedbackController",
           "ControllerBank", "closed_loop", "dfc_eigenvalues", "dfc_rest_radius", "dfc_spectral_radius"]


# ------------------------------------------------------------------------------------- checks
def _finite_vector(name: str, value, size: int) -> np.ndarray:
    array = np.asarray(value, dtype=float).reshape(-1) if np.ndim(value) else np.full(1, float(value))
    if array.shape != (size,):
        raise ValueError(f"{name} must hold {size} number(s); got shape {np.shape(value)}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite; got {array.tolist()}")
    return array


def _positive(name: str, value, allow_inf: bool = False) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive number; got {value!r}") from None
    if not (number > 0 and (allow_inf or np.isfinite(number))):
        raise ValueError(f"{name} must be a positive{'' if allow_inf else ' finite'} number; got {value!r}")
    return number


def _gain(K, m: int | None = None, n: int | None = None) -> np.ndarray:
    """A gain as a finite float array of shape (m, n); a vector is one input (m = 1)."""
    K = np.asarray(K, dtype=float)
    if K.ndim == 1:
        K = K[None, :]
    if K.ndim != 2 or (m is not None and K.shape[0] != m) or (n is not None and K.shape[1] != n):
        raise ValueError(f"a gain must have shape ({m or 'm'}, {n or 'n'}); got {K.shape}")
    if not np.all(np.isfinite(K)):
        raise ValueError("a gain must be finite")
    return K


def _states(x, n: int) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.ndim != 2 or x.shape[1] != n:
        raise ValueError(f"states must have shape (N, {n}); got {x.shape}")
    return x


# ------------------------------------------------------------------------------------- models
def linearize(system: ControlledMap, point, u0=0.0, h: float = 1e-6):
    """Central finite differences of the map at ``(point, u0)``, using only ``system.step``:

    ``A_ij = (F_i(x* + h e_j, u0) - F_i(x* - h e_j, u0)) / 2h``,
    ``B_ij = (F_i(x*, u0 + h e_j) - F_i(x*, u0 - h e_j)) / 2h``,

    the matrices of the local model ``x_{k+1} - F(x*, u0) ≈ A (x_k - x*) + B (u_k - u0)`` that the
    OGY method (Ott, Grebogi & Yorke 1990) is built on. Error O(h^2) plus rounding O(eps / h).
    Returns ``(A (n, n), B (n, m))``. Evaluating the map at chosen states is a use of the model (or
    of a simulator), which the paper's model-free method avoids.
    """
    n, m = system.state_dim, system.input_dim
    x = _finite_vector("point", point, n)
    u = _finite_vector("u0", u0, m)
    h = _positive("h", h)
    eye_n, eye_m = np.eye(n), np.eye(m)
    states = np.concatenate([x + h * eye_n, x - h * eye_n, np.tile(x, (2 * m, 1))])
    inputs = np.concatenate([np.tile(u, (2 * n, 1)), u + h * eye_m, u - h * eye_m])
    out = system.step(states, inputs)
    A = (out[:n] - out[n:2 * n]).T / (2 * h)
    B = (out[2 * n:2 * n + m] - out[2 * n + m:]).T / (2 * h)
    return A, B


def identify_affine_model(system: ControlledMap, center, radius, n_samples: int, input_scale: float,
                          rng: np.random.Generator):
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
    center = _finite_vector("center", center, n)
    radius = _positive("radius", radius)
    input_scale = _positive("input_scale", input_scale)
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


def dlqr_gain(A, B, Q=None, R=None) -> np.ndarray:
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


def dfc_eigenvalues(A, B, K) -> np.ndarray:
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
    K = _gain(K, m, n)
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
        raise ValueError("A and B must be finite")
    BK = B @ K
    return np.linalg.eigvals(np.block([[A - BK, BK], [np.eye(n), np.zeros((n, n))]]))


def dfc_spectral_radius(A, B, K) -> float:
    """Spectral radius of the linearised delayed-feedback loop (:func:`dfc_eigenvalues`): never
    below 1 where A has an eigenvalue 1."""
    return float(np.abs(dfc_eigenvalues(A, B, K)).max())


def dfc_rest_radius(A, B, K) -> float:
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

    def __init__(self, K, target, radius: float, u_max: float = 2.0):
        self.K = _gain(K)
        self.input_dim, self.state_dim = self.K.shape
        self.target = _finite_vector("target", target, self.state_dim)
        self.radius = _positive("radius", radius)
        self.u_max = _positive("u_max", u_max, allow_inf=True)

    def __call__(self, x) -> np.ndarray:
        x = _states(x, self.state_dim)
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

    def __init__(self, K, region: BoxRegion | None = None, u_max: float = 2.0):
        self.K = _gain(K)
        self.input_dim, self.state_dim = self.K.shape
        if region is not None and not isinstance(region, BoxRegion):
            raise ValueError(f"region must be a BoxRegion or None; got {type(region).__name__}")
        if region is not None and region.dim != self.state_dim:
            raise ValueError(f"the region has {region.dim} dimensions, the gain {self.state_dim}")
        self.region = region
        self.u_max = _positive("u_max", u_max, allow_inf=True)
        self._previous: np.ndarray | None = None

    def reset(self, x0) -> None:
        """Forget the past: the next call sees ``x_{k-1} = x0`` (its input is then 0 at x0)."""
        self._previous = _states(x0, self.state_dim).copy()

    def __call__(self, x) -> np.ndarray:
        x = _states(x, self.state_dim)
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


class ControllerBank:
    """E controllers side by side: states of shape (E·B, n) are E blocks of B, block i goes to
    controller i, and the inputs come back as (E·B, m). Lets :func:`closed_loop` run, e.g., all 100
    learners of a training run from the same grid of starts in one batched loop.

    Members of one kind are evaluated together: :class:`OGYController` and
    :class:`DelayedFeedbackController` with stacked gains, and trained
    :class:`~chaos_naf.controller.Controller` objects of one architecture and region with stacked
    weights (batched matrix products over the states inside D only; the arithmetic of
    ``Controller.inputs``, equal to it up to float32 rounding). Any other mix is called block by
    block. :meth:`select` gives the inputs of a subset of the rows, for :func:`closed_loop`.
    """

    def __init__(self, controllers: Sequence):
        from .controller import Controller

        self.controllers = list(controllers)
        if not self.controllers:
            raise ValueError("a ControllerBank needs at least one controller")
        first = self.controllers[0]
        try:
            dims = {(int(c.state_dim), int(c.input_dim)) for c in self.controllers}
        except AttributeError:
            raise ValueError("every controller of a bank needs state_dim and input_dim attributes") from None
        if len(dims) != 1:
            raise ValueError("all controllers of a bank must have the same state and input dimensions")
        self.state_dim, self.input_dim = dims.pop()
        self.size = len(self.controllers)
        self.stateful = any(_is_stateful(c) for c in self.controllers)
        kinds = {type(c) for c in self.controllers}
        self._kind = "loop"
        if kinds == {OGYController}:
            self._kind = "ogy"
            self._params = (np.stack([c.K for c in self.controllers]),            # (E, m, n)
                            np.stack([c.target for c in self.controllers]),       # (E, n)
                            np.array([c.radius for c in self.controllers]),       # (E,)
                            np.array([c.u_max for c in self.controllers]))        # (E,)
        elif kinds == {DelayedFeedbackController} and len({c.region for c in self.controllers}) == 1:
            self._kind = "dfc"
            self._params = (np.stack([c.K for c in self.controllers]),
                            np.array([c.u_max for c in self.controllers]))
            self._region = first.region
            self._previous = None
        elif kinds == {Controller}:
            shapes = {tuple(p.shape for p in c.params) for c in self.controllers}
            regions = {c.region for c in self.controllers}
            scales = {c.mu_scale for c in self.controllers}
            if len(shapes) == 1 and len(regions) == 1 and len(scales) == 1:
                self._kind = "naf"
                params = [c.params for c in self.controllers]
                layers = len(params[0]) // 2
                self._params = ([np.stack([p[2 * l] for p in params]) for l in range(layers)],
                                [np.stack([p[2 * l + 1] for p in params]) for l in range(layers)],
                                np.stack([c.bias for c in self.controllers]))        # (E, m)
                self._region, self._mu_scale = first.region, first.mu_scale
        self._full = {}   # block size -> the row kernel of the whole bank

    def __len__(self) -> int:
        return self.size

    # ----------------------------------------------------------------------------- evaluation
    def _row_kernel(self, member: np.ndarray):
        """A function of states (N', n) → inputs (N', m) where row r belongs to member
        ``member[r]`` (non-decreasing) of a stateless bank of one kind."""
        n, m = self.state_dim, self.input_dim
        if self._kind == "ogy":
            K, target, radius, u_max = (p[member] for p in self._params)   # one set per row

            def ogy(x):
                size = np.abs(x[:, 0] - target[:, 0])
                for i in range(1, n):
                    np.maximum(size, np.abs(x[:, i] - target[:, i]), out=size)
                with np.errstate(invalid="ignore"):
                    near = np.flatnonzero(size < radius)    # OGY acts only here (rarely, in chaos)
                u = np.zeros((len(x), m))
                if len(near):
                    dx = x[near] - target[near]
                    u[near] = np.clip(-np.einsum("rji,ri->rj", K[near], dx), -u_max[near, None], u_max[near, None])
                return u
            return ogy
        if self._kind == "naf":
            weights, biases, bias = self._params
            E, region, mu_scale, last = self.size, self._region, self._mu_scale, len(weights) - 1

            def naf(x):
                # Only states inside D need a network (outside, u = 0). They are gathered per member
                # into dense stacks for batched matrix products; members with similar numbers of
                # such states share a stack (widths within a factor 2), so little is padded.
                # Rounding can differ from Controller.inputs in the last float32 digit.
                s, inside = region.phi(x)
                u = np.zeros((len(x), m))
                idx = np.flatnonzero(inside)
                if len(idx) == 0:
                    return u
                e = member[idx]
                counts = np.bincount(e, minlength=E)
                rank = np.arange(len(idx)) - (np.cumsum(counts) - counts)[e]
                level = np.full(E, -1, dtype=np.int64)
                present = counts > 0
                level[present] = np.ceil(np.log2(np.maximum(counts[present], 2))).astype(np.int64)
                row_level = level[e]
                for lv in np.unique(level[present]):
                    group = np.flatnonzero(level == lv)
                    slot = np.zeros(E, dtype=np.int64)
                    slot[group] = np.arange(len(group))
                    rows = np.flatnonzero(row_level == lv)
                    where = (slot[e[rows]], rank[rows])
                    h = np.zeros((len(group), max(2, int(counts[group].max())), n), dtype=np.float32)
                    h[where] = s[idx[rows]]
                    if len(group) == E:
                        layers, offset = zip(weights, biases), bias
                    else:
                        layers, offset = zip([W[group] for W in weights], [b[group] for b in biases]), bias[group]
                    for layer, (W, b) in enumerate(layers):
                        h = np.matmul(h, W) + b[:, None, :]
                        if layer < last:
                            np.maximum(h, 0.0, out=h)
                    mu = mu_scale * np.tanh(h[..., 1:1 + m].astype(np.float64)) - offset[:, None, :]
                    u[idx[rows]] = mu[where]
                return u
            return naf
        raise AssertionError(self._kind)

    def _blocks(self, x) -> np.ndarray:
        x = _states(x, self.state_dim)
        if len(x) % self.size:
            raise ValueError(f"{len(x)} states do not split into {self.size} equal blocks")
        return x.reshape(self.size, -1, self.state_dim)

    def reset(self, x0) -> None:
        """Reset every stateful member with its own block of ``x0`` (E·B, n)."""
        blocks = self._blocks(x0)
        if self._kind == "dfc":
            self._previous = blocks.copy()
            return
        for controller, block in zip(self.controllers, blocks):
            if _is_stateful(controller):
                controller.reset(block)

    def __call__(self, x) -> np.ndarray:
        blocks = self._blocks(x)
        E, B, n = blocks.shape
        if self._kind == "dfc":
            K, u_max = self._params
            previous = blocks if self._previous is None else self._previous
            if previous.shape != blocks.shape:
                raise ValueError(f"states of shape {blocks.shape} after a reset with shape {previous.shape}")
            difference = previous - blocks
            u = np.clip(np.matmul(difference, K.transpose(0, 2, 1)), -u_max[:, None, None], u_max[:, None, None])
            if self._region is not None:
                u[~self._region.contains(blocks)] = 0.0
            u[~np.isfinite(u)] = 0.0
            self._previous = blocks.copy()
            return u.reshape(E * B, self.input_dim)
        if self._kind == "loop":
            u = np.stack([_inputs(c, block, self.input_dim) for c, block in zip(self.controllers, blocks)])
            return u.reshape(E * B, self.input_dim)
        if B not in self._full:
            self._full = {B: self._row_kernel(np.repeat(np.arange(E), B))}
        return self._full[B](blocks.reshape(E * B, n))

    def select(self, rows, n_rows: int):
        """The bank restricted to some rows of a batch of ``n_rows`` = E·B states: a function of the
        states of those rows (len(rows), n) → their inputs (len(rows), m). :func:`closed_loop` uses it
        to stop computing the inputs of starts that have settled. Stateless banks only."""
        if self.stateful:
            raise ValueError("select() needs stateless controllers")
        if n_rows % self.size:
            raise ValueError(f"{n_rows} states do not split into {self.size} equal blocks")
        rows = np.asarray(rows, dtype=np.int64)
        if np.any(np.diff(rows) < 0) or (len(rows) and (rows[0] < 0 or rows[-1] >= n_rows)):
            raise ValueError(f"rows must be increasing indices into {n_rows} states")
        member = rows // (n_rows // self.size)
        if self._kind != "loop":
            return self._row_kernel(member)
        present, inverse = np.unique(member, return_inverse=True)
        groups = [(self.controllers[e], np.flatnonzero(inverse == j)) for j, e in enumerate(present)]

        def loop(x):
            u = np.empty((len(x), self.input_dim))
            for controller, where in groups:
                u[where] = _inputs(controller, x[where], self.input_dim)
            return u
        return loop


def _is_stateful(controller) -> bool:
    return bool(getattr(controller, "stateful", hasattr(controller, "reset")))


def _inputs(controller, x: np.ndarray, m: int) -> np.ndarray:
    """``controller(x)`` as an array of shape (N, m) (a Controller gives (N,) for m = 1)."""
    u = np.asarray(controller(x), dtype=float)
    if u.shape == (len(x),) and m == 1:
        u = u[:, None]
    if u.shape != (len(x), m):
        raise ValueError(f"the controller returned inputs of shape {u.shape} for {len(x)} states; "
                         f"expected ({len(x)}, {m})")
    return u


# --------------------------------------------------------------------------------- closed loop
def closed_loop(system: ControlledMap, controller, starts, steps: int, *, target, tolerance: float = 1e-3,
                settle_window: int | None = None, settle_tol: float = 1e-7) -> dict:
    """The closed loop ``x_{k+1} = F(x_k, u_k)``, ``u_k = controller(x_k)``, for ``steps`` steps
    from B starts at once (``starts`` of shape (B, n)).

    ``controller`` maps states (B, n) to inputs (B, m) or, for m = 1, (B,) (a trained
    :class:`~chaos_naf.controller.Controller`); a stateful controller (one with ``reset``: delayed
    feedback, or a bank holding such) is reset with the starts first. A start whose orbit leaves D
    or the controller's neighbourhood simply runs on uncontrolled and may come back within ``steps``.

    Returns a dict of arrays over the B starts: ``final_state`` (B, n) ``x_K``; ``reached_step``
    (B,), the first k in 0..K with ``||x_k - target||_2 < tolerance`` or -1; ``final_error`` (B,),
    ``||x_K - target||_2`` (inf for a diverged orbit); ``effort`` (B,), ``sum_k sum_j |u_k^j|``;
    ``final_abs_u`` (B,), ``max_j |u_{K-1}^j|``; ``last_move`` (B,), ``||x_K - x_{K-1}||_inf``;
    ``diverged`` (B,), where the state became non-finite; and ``settled_step`` (B,).

    ``settle_window`` (stateless controllers only; None: off, the exact loop): every
    ``settle_window`` steps, a start whose state stayed within ``settle_tol`` (infinity norm) of
    where the window began, at every step of the window, is taken as settled at step k: its
    remaining steps repeat its last step (state and input held), so its inputs are no longer
    computed. ``settled_step`` is that k (-1 where never). The state then moved less than
    ``settle_tol / settle_window`` per step on average, so holding it misplaces x_K by at most about
    ``settle_tol · steps / settle_window`` even if it kept drifting at that rate.
    """
    n, m = system.state_dim, system.input_dim
    x = _states(np.array(starts, dtype=float), n)
    if not np.all(np.isfinite(x)):
        raise ValueError("starts must be finite")
    if not isinstance(steps, (int, np.integer)) or isinstance(steps, bool) or steps < 1:
        raise ValueError(f"steps must be a positive integer; got {steps!r}")
    target = _finite_vector("target", target, n)
    tolerance = _positive("tolerance", tolerance)
    stateful = _is_stateful(controller)
    if settle_window is not None:
        if not isinstance(settle_window, (int, np.integer)) or isinstance(settle_window, bool) or settle_window < 1:
            raise ValueError(f"settle_window must be a positive integer or None; got {settle_window!r}")
        settle_tol = _positive("settle_tol", settle_tol)
        if stateful:
            raise ValueError("settle_window needs a stateless controller (its input a function of x_k only)")
    N, steps = len(x), int(steps)
    if stateful:
        controller.reset(x)
    # Results of all starts; the working arrays below hold the starts still running.
    final_state, final_u = x.copy(), np.zeros((N, m))
    last_move = np.zeros(N)
    reached = np.full(N, -1, dtype=np.int64)
    settled_step = np.full(N, -1, dtype=np.int64)
    effort = np.zeros(N)
    rows = np.arange(N)
    policy = controller
    act_effort = effort
    tol2 = tolerance * tolerance

    def distance2(states):
        d2 = (states[:, 0] - target[0]) ** 2
        for i in range(1, n):
            d2 += (states[:, i] - target[i]) ** 2
        return d2

    def sup_norm(a, b):
        out = np.abs(a[:, 0] - b[:, 0])
        for i in range(1, n):
            np.maximum(out, np.abs(a[:, i] - b[:, i]), out=out)
        return out

    reached[distance2(x) < tol2] = 0
    act_reached = reached
    anchor, deviation = x, np.zeros(N)
    u = np.zeros((N, m))
    previous = x
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(steps):
            u = _inputs(policy, x, m)
            u[~np.isfinite(u)] = 0.0
            previous = x
            x = system.step(x, u)
            act_effort += np.abs(u[:, 0]) if m == 1 else np.abs(u).sum(axis=1)
            new = (distance2(x) < tol2) & (act_reached < 0)
            act_reached[new] = k + 1
            if settle_window is None:
                continue
            np.maximum(deviation, sup_norm(x, anchor), out=deviation)
            if (k + 1) % settle_window or k + 1 == steps:
                continue
            done = deviation < settle_tol
            if done.any():
                # hold the settled starts: their remaining steps repeat this one
                where = rows[done]
                final_state[where] = x[done]
                final_u[where] = u[done]
                last_move[where] = sup_norm(x[done], previous[done])
                effort[where] = act_effort[done] + (np.abs(u[done]).sum(axis=1)) * (steps - k - 1)
                reached[where] = act_reached[done]
                settled_step[where] = k + 1
                keep = ~done
                rows, x, previous = rows[keep], x[keep], previous[keep]
                act_effort, act_reached = act_effort[keep], act_reached[keep]
                if len(rows) == 0:
                    break
                policy = controller.select(rows, N) if hasattr(controller, "select") else controller
            anchor, deviation = x, np.zeros(len(rows))
        if len(rows):
            final_state[rows] = x
            final_u[rows] = u
            last_move[rows] = sup_norm(x, previous)
            effort[rows] = act_effort
            reached[rows] = act_reached
    diverged = ~np.all(np.isfinite(final_state), axis=1)
    with np.errstate(invalid="ignore", over="ignore"):
        final_error = np.sqrt(distance2(final_state))
    final_error[diverged] = np.inf
    last_move[diverged] = np.inf
    return {"final_state": final_state, "reached_step": reached, "final_error": final_error, "effort": effort,
            "final_abs_u": np.abs(final_u).max(axis=1), "last_move": last_move, "diverged": diverged,
            "settled_step": settled_step}
