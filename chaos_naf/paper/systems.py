"""Controlled discrete-time systems ``x_{k+1} = F(x_k, u_k)`` (Sec. II, Eq. 1) and the paper's
Gumowski–Mira map (Eq. 15–17). Other maps (ours) are in :mod:`chaos_naf.ours.maps`.

The learning method only ever calls :meth:`ControlledMap.step`: it treats the system as a black
box. Everything else a map may know about itself (its true fixed points, its Jacobian) is ground
truth for checking results in tests and in the book, and is never read by the method.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Callable, NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from ..base.validation import as_batch, check_finite

__all__ = ["ControlledMap", "CompiledForm", "GumowskiMira"]


class CompiledForm(NamedTuple):
    """How the compiled engine steps a map (:mod:`chaos_naf.paper.kernels`): one of the map kinds it
    knows and their parameters, optionally measured in units ``z = (x - center) / scale``."""

    kind: str                     #: "gumowski-mira", "henon" or "logistic"
    params: tuple                 #: the kind's parameters, in the kernel's order
    center: tuple | None = None   #: with ``scale``: the state is ``z``, the plant sees ``center + scale z``
    scale: float = 1.0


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
    #: Whether each row of a batch steps as it would alone (bit for bit), as for any map evaluated
    #: elementwise. Then a learner's run does not depend on the other learners stepped with it,
    #: and training may split the learners over processes; a map that integrates a batch together
    #: (one adaptive ODE solve for all rows) sets False.
    rows_independent: bool = True

    def step(self, x: ArrayLike, u: ArrayLike | None = None) -> np.ndarray:
        """One step for N states at once: ``x`` of shape (N, n), ``u`` of shape (N, m) or None (u = 0).

        Returns the next states, shape (N, n). A single state of shape (n,) is accepted as N = 1.
        """
        if isinstance(x, np.ndarray) and x.ndim == 2 and x.shape[1] == self.state_dim and x.dtype == float:
            states = x  # the hot path of every behaviour: already a valid batch
        else:
            states = as_batch("x", x, self.state_dim)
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

    def compiled_form(self) -> CompiledForm | None:
        """The map as the compiled engine steps it, or None (the default): a map it does not know
        trains on the reference engine. A map that answers must step exactly as its ``_step``."""
        return None

    def _defines_step(self, cls) -> bool:
        """Whether this object's ``_step`` is ``cls``'s own (a subclass with other dynamics is not
        the map ``cls`` compiles)."""
        return type(self)._step is cls._step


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
        check_finite(b=b, eta=eta, input_gain=input_gain)
        self.b = float(b)
        self.eta = float(eta)
        self.input_gain = float(input_gain)

    def f1(self, x: np.ndarray | float) -> np.ndarray | float:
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

    def iterate_uncontrolled(self, x: np.ndarray, y: np.ndarray, steps: int,
                             on_step: Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], object]) -> None:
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

    def compiled_form(self) -> CompiledForm | None:
        if not self._defines_step(GumowskiMira):
            return None
        return CompiledForm("gumowski-mira", (self.b, self.eta, self.input_gain))
