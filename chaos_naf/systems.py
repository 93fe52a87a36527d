"""Controlled discrete-time systems ``x_{k+1} = F(x_k, u_k)`` (Sec. II, Eq. 1).

The learning method only ever calls :meth:`ControlledMap.step`: it treats the system as a black
box. Everything else a map may know about itself (its true fixed points, its Jacobian) is ground
truth for checking results in tests and in the book, and is never read by the method.
"""
from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

__all__ = ["ControlledMap", "GumowskiMira", "Henon", "Logistic", "Rescaled"]


def _as_batch(name: str, value, width: int) -> np.ndarray:
    """``value`` as a float array of shape (N, width), with a clear error otherwise."""
    array = np.asarray(value, dtype=float)
    if array.ndim == 1 and array.shape[0] == width:
        array = array[None, :]
    if array.ndim != 2 or array.shape[1] != width:
        raise ValueError(f"{name} must have shape (N, {width}); got shape {np.shape(value)}")
    return array


def _check_finite(**values) -> None:
    """A clear ValueError naming the first parameter that is not a finite number."""
    for label, value in values.items():
        if not np.isfinite(value):
            raise ValueError(f"{label} must be a finite number; got {value!r}")


class ControlledMap(ABC):
    """A controlled map ``x_{k+1} = F(x_k, u_k)`` with ``x`` in R^n and ``u`` in R^m (Eq. 1).

    Subclasses set :attr:`state_dim` and :attr:`input_dim` and implement :meth:`_step` on batches.
    """

    state_dim: int
    input_dim: int
    name: str = "map"
    #: A start whose closed loop the evaluation reports separately (the paper's Fig. 7 start for
    #: the Gumowski–Mira map), or None. It must lie in the map's basin.
    reference_start: np.ndarray | None = None

    def step(self, x, u=None) -> np.ndarray:
        """One step for N states at once: ``x`` of shape (N, n), ``u`` of shape (N, m) or None (u = 0).

        Returns the next states, shape (N, n). A single state of shape (n,) is accepted as N = 1.
        """
        if isinstance(x, np.ndarray) and x.ndim == 2 and x.shape[1] == self.state_dim and x.dtype == float:
            states = x  # the hot path of every behaviour: already a valid batch
        else:
            states = _as_batch("x", x, self.state_dim)
        if u is None:
            inputs = np.zeros((states.shape[0], self.input_dim))
        else:
            inputs = np.asarray(u, dtype=float).reshape(states.shape[0], self.input_dim)
        return self._step(states, inputs)

    @abstractmethod
    def _step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The map on validated arrays ``x`` (N, n) and ``u`` (N, m)."""

    def true_fixed_points(self) -> np.ndarray:
        """Ground truth for checking only (the method never reads it): fixed points, shape (F, n)."""
        raise NotImplementedError(f"{type(self).__name__} does not know its fixed points")

    def parameters(self) -> dict:
        """The map's parameters, for metadata files."""
        return {}


class GumowskiMira(ControlledMap):
    """The controlled Gumowski–Mira map, Eq. (15)–(17):

    ``x_{k+1} = y_k + b (1 - 0.05 y_k^2) y_k + f1(x_k) + g u_k``          (15)
    ``y_{k+1} = -x_k + f1(x_{k+1})``                                     (16)
    ``f1(x) = eta x + 2 (1 - eta) x^2 / (1 + x^2)``                       (17)

    with the paper's ``b = 0.008``, ``eta = -0.8`` and input gain ``g = 0.1``. Its fixed points are
    (0, 0) and (1, 0); at (1, 0) the Jacobian has eigenvalues 1 and 1 + b = 1.008, a degenerate,
    weakly unstable point.
    """

    state_dim = 2
    input_dim = 1
    name = "gumowski-mira"
    reference_start = np.array([0.2, 1.8])     # x0 of the paper's Fig. 7
    reference_start.flags.writeable = False     # shared by every instance (and evaluate.PAPER_START)

    def __init__(self, b: float = 0.008, eta: float = -0.8, input_gain: float = 0.1):
        _check_finite(b=b, eta=eta, input_gain=input_gain)
        self.b = float(b)
        self.eta = float(eta)
        self.input_gain = float(input_gain)

    def f1(self, x):
        """Eq. (17), written as ``eta x + c - c / (1 + x^2)`` with ``c = 2 (1 - eta)`` (fewer operations)."""
        c = 2.0 * (1.0 - self.eta)
        return self.eta * x + c - c / (1.0 + x * x)

    def _step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        xk, yk = x[:, 0], x[:, 1]
        x_next = yk * (1.0 + self.b - 0.05 * self.b * yk * yk) + self.f1(xk) + self.input_gain * u[:, 0]
        out = np.empty_like(x)
        out[:, 0] = x_next
        out[:, 1] = self.f1(x_next) - xk
        return out

    def iterate_uncontrolled(self, x: np.ndarray, y: np.ndarray, steps: int, on_step) -> None:
        """Fast in-place iteration of the uncontrolled map (u = 0) over column arrays ``x``, ``y``.

        ``on_step(x_k, y_k, x_{k+1}, y_{k+1})`` is called after every step; it must not keep
        references to the arrays, which are reused. Arithmetic is the same as :meth:`step`; the
        arrays are preallocated so that a chunk of a few thousand states stays in cache.
        """
        b, eta = self.b, self.eta
        c = 2.0 * (1.0 - eta)
        t1, t2 = np.empty_like(x), np.empty_like(x)
        x_next, y_next = np.empty_like(x), np.empty_like(x)
        for _ in range(steps):
            # x_next = y (1 + b - 0.05 b y^2) + f1(x)
            np.multiply(y, y, out=t2)
            t2 *= -0.05 * b
            t2 += 1.0 + b
            t2 *= y
            self._f1_into(x, t1, eta, c)
            np.add(t2, t1, out=x_next)
            # y_next = f1(x_next) - x
            self._f1_into(x_next, y_next, eta, c)
            y_next -= x
            on_step(x, y, x_next, y_next)
            x, x_next = x_next, x
            y, y_next = y_next, y

    @staticmethod
    def _f1_into(x: np.ndarray, out: np.ndarray, eta: float, c: float) -> None:
        np.multiply(x, x, out=out)
        out += 1.0
        np.divide(-c, out, out=out)
        out += c
        out += eta * x

    def true_fixed_points(self) -> np.ndarray:
        """(0, 0) and (1, 0): f1(0) = 0 and f1(1) = 1 make both fixed for every b and eta."""
        return np.array([[0.0, 0.0], [1.0, 0.0]])

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """Ground truth for checking: dF/dx at a state ``x`` of shape (2,), u = 0."""
        xk, yk = float(x[0]), float(x[1])
        c = 2.0 * (1.0 - self.eta)
        df1 = lambda z: self.eta + 2.0 * c * z / (1.0 + z * z) ** 2  # noqa: E731
        x_next = self.step(np.array([[xk, yk]]))[0, 0]
        dx_dx, dx_dy = df1(xk), 1.0 + self.b - 0.15 * self.b * yk * yk
        return np.array([[dx_dx, dx_dy], [df1(x_next) * dx_dx - 1.0, df1(x_next) * dx_dy]])

    def parameters(self) -> dict:
        return {"b": self.b, "eta": self.eta, "input_gain": self.input_gain}


class Henon(ControlledMap):
    """The controlled Hénon map (Hénon 1976), the input added to ``x``:

    ``x_{k+1} = 1 - a x_k^2 + y_k + g u_k``
    ``y_{k+1} = b x_k``

    with Hénon's ``a = 1.4``, ``b = 0.3``. Its fixed points are ``x* = (b - 1 ± sqrt((1 - b)^2 + 4a)) / 2a``,
    ``y* = b x*``; the one in the attractor, (0.6314, 0.1894), is a hyperbolic saddle with the
    Jacobian's eigenvalues 0.156 and -1.924, the textbook example of the OGY method.

    The input gain ``g = 0.04`` is ours. The NAF's input is bounded by ``|mu| <= 2``
    (``Config.mu_scale``), so the policy's largest kick is ``2 g = 0.08`` in ``x``: enough to cancel
    the unstable deviation ``1.92 |x - x*|`` within 0.04 of the fixed point, which the chaotic orbit
    passes often. Beyond the attractor's basin the map diverges to infinity. Kicks ``g |u|`` of up to
    0.3 (``|u| <= 7.5``: the policy's bound plus the largest exploration noise of ``sigma = 0.5``)
    at every step inside a box of half-width 0.2 around the fixed point keep the orbit in the basin;
    random kicks of 0.25 inside a box of half-width 0.3 throw a tenth of the orbits out.
    """

    state_dim = 2
    input_dim = 1
    name = "henon"

    def __init__(self, a: float = 1.4, b: float = 0.3, input_gain: float = 0.04):
        _check_finite(a=a, b=b, input_gain=input_gain)
        if a <= 0:
            raise ValueError(f"a must be positive (the quadratic term, which gives real fixed points); got {a!r}")
        self.a = float(a)
        self.b = float(b)
        self.input_gain = float(input_gain)

    def _step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        xk, yk = x[:, 0], x[:, 1]
        out = np.empty_like(x)
        out[:, 0] = 1.0 - self.a * xk * xk + yk + self.input_gain * u[:, 0]
        out[:, 1] = self.b * xk
        return out

    def true_fixed_points(self) -> np.ndarray:
        """Ground truth for checking only: both roots of ``a x^2 + (1 - b) x - 1 = 0``, with
        ``y = b x``; the attractor's saddle (the positive root) first."""
        root = np.sqrt((1.0 - self.b) ** 2 + 4.0 * self.a)
        x = np.array([self.b - 1.0 + root, self.b - 1.0 - root]) / (2.0 * self.a)
        return np.stack([x, self.b * x], axis=1)

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """Ground truth for checking: dF/dx = [[-2 a x, 1], [b, 0]] at a state ``x`` of shape (2,), u = 0."""
        return np.array([[-2.0 * self.a * float(x[0]), 1.0], [self.b, 0.0]])

    def parameters(self) -> dict:
        return {"a": self.a, "b": self.b, "input_gain": self.input_gain}


class Logistic(ControlledMap):
    """The controlled logistic map (May 1976), a one-dimensional plant:

    ``x_{k+1} = r x_k (1 - x_k) + g u_k``

    with ``r = 3.9`` (chaotic). Its fixed points are 0 and ``x* = 1 - 1/r`` = 0.7436, where the
    multiplier is ``F'(x*) = 2 - r = -1.9``: an unstable, flip-type fixed point in the attractor.

    The input gain ``g = 0.02`` is ours. For ``r <= 4`` the uncontrolled map keeps [0, 1]; a state
    pushed above 1 lands below 0 and from there diverges. In a box of half-width 0.05 around ``x*``
    the map's values stay below ``F(x* - 0.05) = 0.829``, so kicks ``g |u|`` up to 0.17 are safe:
    ``|u| <= 8``, the policy's bound ``|mu| <= 2`` (``Config.mu_scale``) plus the largest
    exploration noise. The policy's own kick ``2 g = 0.04`` cancels the deviation
    ``1.9 |x - x*|`` within 0.02 of the fixed point.
    """

    state_dim = 1
    input_dim = 1
    name = "logistic"

    def __init__(self, r: float = 3.9, input_gain: float = 0.02):
        _check_finite(r=r, input_gain=input_gain)
        if not 0 < r <= 4:
            raise ValueError(f"r must lie in (0, 4], where the map keeps [0, 1]; got {r!r}")
        self.r = float(r)
        self.input_gain = float(input_gain)

    def _step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self.r * x * (1.0 - x) + self.input_gain * u

    def true_fixed_points(self) -> np.ndarray:
        """Ground truth for checking only: 0 and ``1 - 1/r``, the roots of ``r x (1 - x) = x``."""
        return np.array([[0.0], [1.0 - 1.0 / self.r]])

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """Ground truth for checking: dF/dx = r (1 - 2x) at a state ``x`` of shape (1,), u = 0 (as a 1x1 array)."""
        return np.array([[self.r * (1.0 - 2.0 * float(x[0]))]])

    def parameters(self) -> dict:
        return {"r": self.r, "input_gain": self.input_gain}


class Rescaled(ControlledMap):
    """Ours: a plant whose state is measured in other units, ``z = (x - center) / scale``:

    ``z_{k+1} = (F(center + scale z_k, u_k) - center) / scale``

    The dynamics, the input and the basin are the plant's; only the numbers a learner sees change.
    With ``center`` the estimate ``x_hat_f`` of Sec. II and ``scale`` the half-width of D, the box D
    becomes the paper's ``||z||_inf <= 1`` (Fig. 1), whatever the plant's own scale: the NAF's
    inputs are raw states, and its default initialisation resolves features of order 1, not 0.05.
    Choosing the units needs no model, only the estimate from uncontrolled data.
    """

    def __init__(self, plant: ControlledMap, center, scale: float):
        center = np.asarray(center, dtype=float).reshape(-1)
        if center.shape != (plant.state_dim,) or not np.all(np.isfinite(center)):
            raise ValueError(f"center must be {plant.state_dim} finite number(s); got {center.tolist()}")
        if not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be a positive finite number; got {scale!r}")
        self.plant, self.center, self.scale = plant, center, float(scale)
        self.state_dim, self.input_dim = plant.state_dim, plant.input_dim
        self.name = f"{plant.name}-rescaled"

    def to_plant(self, z) -> np.ndarray:
        """States ``x = center + scale z`` in the plant's own units."""
        return self.center + self.scale * np.asarray(z, dtype=float)

    def from_plant(self, x) -> np.ndarray:
        """States ``z = (x - center) / scale`` in the rescaled units."""
        return (np.asarray(x, dtype=float) - self.center) / self.scale

    def _step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self.from_plant(self.plant.step(self.to_plant(x), u))

    def true_fixed_points(self) -> np.ndarray:
        """Ground truth for checking only: the plant's fixed points in the rescaled units."""
        return self.from_plant(self.plant.true_fixed_points())

    def parameters(self) -> dict:
        return {"plant": f"{type(self.plant).__module__}.{type(self.plant).__qualname__}",
                **{f"plant_{key}": value for key, value in self.plant.parameters().items()},
                "center": self.center.tolist(), "scale": self.scale}
