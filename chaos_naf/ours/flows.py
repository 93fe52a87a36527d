"""Continuous-time chaotic flows controlled through a Poincaré map (ours, not the paper's).

The paper's conclusion names continuous-time systems through a Poincaré map as future work. A
flow becomes a :class:`~chaos_naf.paper.systems.ControlledMap` by taking the state at its successive
crossings of a section as the discrete state: ``x_{k+1} = P(x_k, u_k)`` is where the orbit that
starts at ``x_k`` on the section next crosses it, with the input ``u_k`` held constant during the
return. The learning method sees only :meth:`ControlledMap.step`, so the trainer is unchanged.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import fsolve

from ..paper.systems import ControlledMap
from ..base.validation import as_batch, check_number
from .baselines import linearize

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

__all__ = ["RosslerReturnMap"]

#: Explicit Runge–Kutta methods of ``solve_ivp`` with dense output for event location.
_METHODS = ("RK23", "RK45", "DOP853")


def _finite(name: str, value) -> float:
    return check_number(name, value)


def _positive(name: str, value) -> float:
    return check_number(name, value, low=0, low_open=True)


def _section_event(copy: int):
    """The event ``y = 0`` of copy ``copy`` of the stacked system, crossed downwards (``ẏ < 0``)."""
    def event(t, stacked):
        return stacked[3 * copy + 1]
    event.direction = -1.0
    return event


class RosslerReturnMap(ControlledMap):
    """The controlled return map of the Rössler flow (Rössler 1976)

    ``ẋ = -y - z``,   ``ẏ = x + a y``,   ``ż = b + z (x - (c + g u))``

    with ``a = b = 0.2``, ``c = 5.7`` on the Poincaré section ``Σ = {y = 0, ẏ < 0}``. On ``y = 0``
    the second equation reads ``ẏ = x``, so ``Σ`` is the half-plane ``{y = 0, x < 0}``, crossed
    transversally wherever ``x < 0``. The discrete state is the crossing's ``(x, z)``.

    ``P(x_k, u_k) = (x(T), z(T))`` where ``T`` is the first time after departure at which the
    orbit from ``(x_k, 0, z_k)`` crosses ``Σ`` downwards, integrated with ``solve_ivp`` (``method``,
    ``rtol``, ``atol``) and its event detection, with the input held at ``u_k`` for the whole
    return. The input perturbs the parameter ``c`` by ``g u`` (``g = input_gain``), as OGY perturb
    an accessible system parameter: the NAF's ``|μ| ≤ 2`` keeps ``c`` within ``5.7 ± 0.4``. With
    ``g = 0.2`` one return under ``|u| ≤ 2`` moves the crossing by up to 1.4 in x; the period-1
    orbit stretches a deviation ``d`` to about ``2.4 d``, so the input can cancel ``|d| ≤ 0.58``
    in one return and shrink ``|d| < 1.0`` (``g = 0.1`` halves that reach).

    A state off ``Σ`` (``x ≥ 0``) is read as the point ``(x, 0, z)`` of the plane ``y = 0`` and
    integrated to its first downward crossing all the same. Batches of N states are integrated as
    one stacked system of 3N equations with N event functions; the solver's step sizes are then
    shared, so a state's image depends on its batch at the level of the tolerances, no more.
    """

    state_dim = 2
    input_dim = 1
    name = "rossler-return-map"
    #: One solve_ivp call integrates the whole batch with shared adaptive steps: a row's return
    #: depends, at rounding level, on the rows integrated with it (so training keeps its learners
    #: in one process, :func:`~chaos_naf.runs.parallel.train_in_parallel`).
    rows_independent = False

    #: Time integrated without event detection before the section events are watched: a start on
    #: ``Σ`` lies on ``y = 0`` itself. The flow turns about the z axis at an angular speed near 1,
    #: so an orbit is far from ``Σ`` by then; a return on the attractor takes 4.7–6.4 time units.
    DEPARTURE_TIME = 1.0

    def __init__(self, a: float = 0.2, b: float = 0.2, c: float = 5.7, input_gain: float = 0.2, *,
                 method: str = "DOP853", rtol: float = 1e-7, atol: float = 1e-10,
                 integration_chunk: float = 6.5, max_return_time: float = 100.0):
        self.a, self.b = _finite("a", a), _finite("b", b)
        self.c, self.input_gain = _finite("c", c), _finite("input_gain", input_gain)
        if method not in _METHODS:
            raise ValueError(f"method must be one of {', '.join(_METHODS)}; got {method!r}")
        self.method = method
        self.rtol, self.atol = _positive("rtol", rtol), _positive("atol", atol)
        # One solve_ivp call integrates this long; copies that have not returned yet (starts off
        # the attractor) go on in a further call. 6.5 covers every return on the attractor.
        self.integration_chunk = _positive("integration_chunk", integration_chunk)
        self.max_return_time = _positive("max_return_time", max_return_time)
        self._fixed_point = None

    # ------------------------------------------------------------------------------- the flow
    def vector_field(self, t: float, xyz: ArrayLike, c: ArrayLike | None = None) -> np.ndarray:
        """The Rössler equations at the points ``xyz`` of shape (3,) or (3, P), with the parameter
        ``c`` (a number, or one per point; default: the uncontrolled ``c``)."""
        points = np.asarray(xyz, dtype=float)
        c = np.asarray(self.c if c is None else c, dtype=float)
        return self._stacked_field(c)(t, points.T.ravel()).reshape(-1, 3).T.reshape(points.shape)

    def _stacked_field(self, c: np.ndarray):
        """The right-hand side of P copies stacked as ``[x_1, y_1, z_1, x_2, ...]``, copy i with
        ``c[i]``: strided views and one output array, since solve_ivp calls it ~800 times a return."""
        a, b = self.a, self.b

        def field(t, stacked):
            x, y, z = stacked[0::3], stacked[1::3], stacked[2::3]
            out = np.empty_like(stacked)
            out[0::3] = -y - z
            out[1::3] = x + a * y
            out[2::3] = b + z * (x - c)
            return out
        return field

    def _returns(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First returns of the states ``x`` (N, 2) under inputs ``u`` (N, 1): crossings (N, 2)
        and return times (N,)."""
        if not np.all(np.isfinite(x)):
            raise ValueError(f"states must be finite; got {x[~np.isfinite(x).all(axis=1)][:3].tolist()}")
        if not np.all(np.isfinite(u)):
            raise ValueError(f"inputs must be finite; got {u[~np.isfinite(u).all(axis=1)][:3].tolist()}")
        count = len(x)
        points = np.column_stack([x[:, 0], np.zeros(count), x[:, 1]])
        c = self.c + self.input_gain * u[:, 0]
        # Leave the section without event detection: every start on it satisfies y = 0 with
        # ẏ < 0, an "event" at t = 0 whose root finding would cost as much as the real crossing.
        points = self._solve(points, c, 0.0, self.DEPARTURE_TIME, events=False).y[:, -1].reshape(count, 3)
        crossing, return_time = np.empty((count, 2)), np.empty(count)
        pending, elapsed = np.arange(count), self.DEPARTURE_TIME
        while pending.size:
            if elapsed >= self.max_return_time:
                raise RuntimeError(f"{pending.size} state(s) did not return to the section within "
                                   f"t = {self.max_return_time}, e.g. {x[pending[0]].tolist()}")
            solution = self._solve(points[pending], c[pending], elapsed, elapsed + self.integration_chunk,
                                   events=True)
            returned = np.array([times.size > 0 for times in solution.t_events], dtype=bool)
            for i in np.flatnonzero(returned):
                crossing[pending[i]] = solution.y_events[i][0, [3 * i, 3 * i + 2]]
                return_time[pending[i]] = solution.t_events[i][0]
            points[pending] = solution.y[:, -1].reshape(len(pending), 3)
            pending, elapsed = pending[~returned], elapsed + self.integration_chunk
        return crossing, return_time

    def _solve(self, points: np.ndarray, c: np.ndarray, start: float, end: float, events: bool):
        """One ``solve_ivp`` call over ``[start, end]`` for the 3-D points (P, 3) stacked, with the
        P section events (each copy's downward crossings of y = 0) when ``events``."""
        solution = solve_ivp(self._stacked_field(c), (start, end), points.ravel(), method=self.method,
                             rtol=self.rtol, atol=self.atol,
                             events=[_section_event(i) for i in range(len(points))] if events else None)
        if solution.status == -1:
            raise RuntimeError(f"solve_ivp failed: {solution.message}")
        return solution

    def _step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self._returns(x, u)[0]

    def return_times(self, x: ArrayLike, u: ArrayLike | None = None) -> np.ndarray:
        """Time of flight from each state of ``x`` (N, 2) to its next crossing of the section."""
        states = as_batch("x", x, self.state_dim)
        inputs = np.zeros((len(states), 1)) if u is None else np.asarray(u, dtype=float).reshape(len(states), 1)
        return self._returns(states, inputs)[1]

    def return_trajectory(self, x: ArrayLike, u: float = 0.0, points: int = 400) -> tuple[np.ndarray, np.ndarray]:
        """The continuous orbit of one return from the section state ``x = (x, z)`` under the
        input ``u``, for plots: times (points,) from 0 to the return time, and the states (points, 3)."""
        state = np.asarray(x, dtype=float)
        if state.shape != (2,) or not np.all(np.isfinite(state)):
            raise ValueError(f"x must be two finite numbers (x, z) on the section; got {x!r}")
        u = _finite("u", u)
        if isinstance(points, bool) or not isinstance(points, (int, np.integer)) or points < 2:
            raise ValueError(f"points must be an integer >= 2; got {points!r}")
        period = self.return_times(state[None, :], [[u]])[0]
        c = np.array([self.c + self.input_gain * u])
        solution = solve_ivp(self._stacked_field(c), (0.0, period), [state[0], 0.0, state[1]],
                             method=self.method, rtol=self.rtol, atol=self.atol, dense_output=True)
        times = np.linspace(0.0, period, int(points))
        return times, solution.sol(times).T

    # ------------------------------------------------------------ ground truth, for checking only
    def true_fixed_points(self) -> np.ndarray:
        """The crossing of the period-1 orbit, shape (1, 2): a sign change of ``P_x(x, z) - x`` on a
        grid of the section's attractor band ``x ∈ [-10, -3]`` (z = 0.02) brackets it, and
        ``fsolve`` solves ``P(x) = x`` from there (``xtol = 1e-12``). Computed once."""
        if self._fixed_point is None:
            grid = np.column_stack([np.linspace(-10.0, -3.0, 71), np.full(71, 0.02)])
            gap = self.step(grid)[:, 0] - grid[:, 0]
            change = np.flatnonzero(np.sign(gap[:-1]) != np.sign(gap[1:]))
            if change.size != 1:
                raise RuntimeError(f"expected one period-1 crossing in x ∈ [-10, -3]; found {change.size}")
            guess = grid[change[0]]
            point, _, found, message = fsolve(lambda s: self.step(s[None, :])[0] - s, guess,
                                              xtol=1e-12, full_output=True)
            if found != 1:
                raise RuntimeError(f"the fixed-point search did not converge: {message}")
            self._fixed_point = point[None, :]
        return self._fixed_point.copy()

    def jacobian(self, x: ArrayLike, h: float = 1e-6) -> np.ndarray:
        """Ground truth for checking: ``dP/dx`` at the section state ``x`` (2,), u = 0, by the central
        differences of :func:`~chaos_naf.ours.baselines.linearize`. Its perturbed states go through one
        ``step``, hence one stacked integration: they share its step sizes, so the difference does
        not see the step control."""
        state = np.asarray(x, dtype=float)
        if state.shape != (2,) or not np.all(np.isfinite(state)):
            raise ValueError(f"x must be two finite numbers (x, z); got {x!r}")
        return linearize(self, state, h=_positive("h", h))[0]

    def parameters(self) -> dict:
        return {"a": self.a, "b": self.b, "c": self.c, "input_gain": self.input_gain,
                "section": "y = 0, dy/dt < 0", "method": self.method, "rtol": self.rtol, "atol": self.atol,
                "integration_chunk": self.integration_chunk, "max_return_time": self.max_return_time}
