"""Ours, not the paper's: more controlled maps for the unchanged pipeline (the book's chapter 8).

* :class:`Henon` — the Hénon map, a hyperbolic saddle (the textbook OGY example);
* :class:`Logistic` — the logistic map, a one-dimensional flip-type fixed point;
* :class:`Rescaled` — any plant measured in the units of D (``z = (x - center) / scale``).

Like the paper's map they are :class:`~chaos_naf.paper.systems.ControlledMap` objects: the method
calls only ``step``; fixed points and Jacobians are ground truth for checking.
"""
from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from ..paper.systems import CompiledForm, ControlledMap
from ..base.validation import check_finite

__all__ = ["Henon", "Logistic", "Rescaled"]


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
        check_finite(a=a, b=b, input_gain=input_gain)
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

    def compiled_form(self) -> CompiledForm | None:
        return CompiledForm("henon", (self.a, self.b, self.input_gain)) if self._defines_step(Henon) else None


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
        check_finite(r=r, input_gain=input_gain)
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

    def compiled_form(self) -> CompiledForm | None:
        return CompiledForm("logistic", (self.r, self.input_gain)) if self._defines_step(Logistic) else None


class Rescaled(ControlledMap):
    """Ours: a plant whose state is measured in other units, ``z = (x - center) / scale``:

    ``z_{k+1} = (F(center + scale z_k, u_k) - center) / scale``

    The dynamics, the input and the basin are the plant's; only the numbers a learner sees change.
    With ``center`` the estimate ``x_hat_f`` of Sec. II and ``scale`` the half-width of D, the box D
    becomes the paper's ``||z||_inf <= 1`` (Fig. 1), whatever the plant's own scale: the NAF's
    inputs are raw states, and its default initialisation resolves features of order 1, not 0.05.
    Choosing the units needs no model, only the estimate from uncontrolled data.
    """

    def __init__(self, plant: ControlledMap, center: ArrayLike, scale: float):
        center = np.asarray(center, dtype=float).reshape(-1)
        if center.shape != (plant.state_dim,) or not np.all(np.isfinite(center)):
            raise ValueError(f"center must be {plant.state_dim} finite number(s); got {center.tolist()}")
        if not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be a positive finite number; got {scale!r}")
        self.plant, self.center, self.scale = plant, center, float(scale)
        self.rows_independent = plant.rows_independent   # the plant's batches, in other units
        self.state_dim, self.input_dim = plant.state_dim, plant.input_dim
        self.name = f"{plant.name}-rescaled"

    def to_plant(self, z: ArrayLike) -> np.ndarray:
        """States ``x = center + scale z`` in the plant's own units."""
        return self.center + self.scale * np.asarray(z, dtype=float)

    def from_plant(self, x: ArrayLike) -> np.ndarray:
        """States ``z = (x - center) / scale`` in the rescaled units."""
        return (np.asarray(x, dtype=float) - self.center) / self.scale

    def _step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self.from_plant(self.plant.step(self.to_plant(x), u))

    def compiled_form(self) -> CompiledForm | None:
        """The plant's form in these units (None where the plant has none, or is rescaled itself)."""
        form = self.plant.compiled_form() if self._defines_step(Rescaled) else None
        if form is None or form.center is not None:
            return None
        return CompiledForm(form.kind, form.params, tuple(self.center.tolist()), self.scale)

    def true_fixed_points(self) -> np.ndarray:
        """Ground truth for checking only: the plant's fixed points in the rescaled units."""
        return self.from_plant(self.plant.true_fixed_points())

    def parameters(self) -> dict:
        return {"plant": f"{type(self.plant).__module__}.{type(self.plant).__qualname__}",
                **{f"plant_{key}": value for key, value in self.plant.parameters().items()},
                "center": self.center.tolist(), "scale": self.scale}
