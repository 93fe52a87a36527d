"""Ours, not the paper's: every discrete map of the `dysts` catalogue (Gilpin 2021) as a plant of the
unchanged pipeline (the book's chapter 13).

* :class:`DystsMap` — any map of ``dysts.maps`` as a :class:`~chaos_naf.paper.systems.ControlledMap`:
  dysts' own equations (its ``_rhs``, evaluated on all rows at once) and published parameters, with an
  additive input on one coordinate, ``x_{k+1} = F(x_k) + g u_k e_j``;
* :data:`ACTUATORS` — the actuated coordinate ``j`` of each map, with its reason;
* :func:`map_settings` — the settings of a new map, from an uncontrolled orbit only: the start box,
  the half-width of D, the input gain and Sec. II's ``eps``;
* :func:`true_fixed_points` — Newton's method with a finite-difference Jacobian on dysts' equations,
  and the multipliers there (ground truth, for checking only);
* :func:`nonsmooth`, :func:`best_dfc_gain` — checks and the delayed-feedback gain from the true
  linearisation (for the baselines only).

One map's row of the chapter's table, measured, is :func:`chaos_naf.runs.catalogue_study.catalogue_row`.

The method reads nothing of a map but ``step``. The settings read only uncontrolled orbits; the
true fixed points and the linearisation behind OGY and delayed feedback are ground truth, used
only to check and to compare. The maps train on the reference engine (:meth:`DystsMap.compiled_form`
is None).

The rules for a new map (ours), with ``S`` the largest extent of the uncontrolled attractor over
its coordinates (the 0.5 % to 99.5 % quantiles of a long orbit from dysts' initial condition):

==========================  ======================================================================
start box                   dysts' initial condition ± 1 % of each coordinate's extent
half-width ``h`` of D       ``0.05 S`` (the logistic map's of chapter 8: 0.05 on [0, 1])
input gain ``g``            ``0.3 h``: the policy's largest kick ``2 g`` is 0.6 of D's half-width
Sec. II's ``eps``           ``0.4 h`` (chapter 8's 0.02 for the logistic map)
schedule                    chapter 8's: 500 x 500 uncontrolled updates, M = 8, K = 1500, k_p = 15
units                       D (chapter 8: the NAF learns a map only in the units of D)
==========================  ======================================================================
"""
from __future__ import annotations

import functools
import math
import warnings

import numpy as np
from numpy.typing import ArrayLike

from ..paper.systems import CompiledForm, ControlledMap
from ..base.validation import check_finite

__all__ = ["MAP_NAMES", "ACTUATORS", "DystsMap", "map_settings", "attractor", "true_fixed_points",
           "multipliers", "nonsmooth", "best_dfc_gain", "HALF_WIDTH_SHARE", "GAIN_PER_HALF_WIDTH", "EPS_PER_HALF_WIDTH",
           "EXACT_TOL"]

#: Every map class of ``dysts.maps`` 0.96, in alphabetical order.
MAP_NAMES = ("Baker", "Bedhead", "BlinkingVortexMap", "Bogdanov", "Chebyshev", "Chirikov", "Circle", "DeJong",
             "Duffing", "Gauss", "Gingerbreadman", "GumowskiMira", "Henon", "Hopalong", "Ikeda", "KaplanYorke",
             "Logistic", "MaynardSmith", "Pickover", "Ricker", "Svensson", "Tent", "Tinkerbell")

#: The actuated coordinate of each map (index into dysts' state) and why. The default is the first
#: coordinate, the one dysts' equations compute first; a map whose first coordinate only copies the
#: second (``x' = y``) is actuated on the second, where its nonlinearity acts.
ACTUATORS = {
    "Baker": (0, "x, the stretched coordinate"),
    "Bedhead": (0, "x, the first coordinate (both equations are nonlinear)"),
    "BlinkingVortexMap": (0, "the radius r of the tracer"),
    "Bogdanov": (1, "y, which enters both updates (x' = x + y')"),
    "Chebyshev": (0, "the only coordinate"),
    "Chirikov": (0, "the momentum p, which enters both updates (x' = x + p')"),
    "Circle": (0, "the only coordinate"),
    "DeJong": (0, "x, the first coordinate (both equations are nonlinear)"),
    "Duffing": (1, "y: x' = y only copies it"),
    "Gauss": (0, "the only coordinate"),
    "Gingerbreadman": (0, "x, the nonlinear update (y' = x copies it)"),
    "GumowskiMira": (0, "x, as the paper's Eq. (15)"),
    "Henon": (0, "x, as chapter 8's Hénon map"),
    "Hopalong": (0, "x, the nonlinear update"),
    "Ikeda": (0, "x, the real part of the field"),
    "KaplanYorke": (1, "y: x is the doubling map, which an additive input cannot hold"),
    "Logistic": (0, "the only coordinate"),
    "MaynardSmith": (1, "y: x' = y only copies it"),
    "Pickover": (0, "x, the first coordinate (both equations are nonlinear)"),
    "Ricker": (0, "the only coordinate"),
    "Svensson": (0, "x, the first coordinate (both equations are nonlinear)"),
    "Tent": (0, "the only coordinate"),
    "Tinkerbell": (0, "x, the first coordinate (both equations are nonlinear)"),
}

HALF_WIDTH_SHARE = 0.05      #: h = HALF_WIDTH_SHARE * S
GAIN_PER_HALF_WIDTH = 0.3    #: g = GAIN_PER_HALF_WIDTH * h
EPS_PER_HALF_WIDTH = 0.4     #: Sec. II's eps = EPS_PER_HALF_WIDTH * h
EXACT_TOL = 1e-9             #: "exact": a closed loop ends within this distance of the true fixed point


def _check_name(name: str) -> str:
    if name not in MAP_NAMES:
        raise ValueError(f"unknown dysts map {name!r}; expected one of {', '.join(MAP_NAMES)}")
    return name


@functools.lru_cache(maxsize=None)
def _dysts_map(name: str):
    """dysts' map object of class ``name`` with its published parameters (imported on first use)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import dysts.maps

        return getattr(dysts.maps, _check_name(name))()


def _dysts_parameters(name: str) -> tuple:
    return tuple(float(v) for v in _dysts_map(name).param_list)


def _vortex_rhs(rt, tt, a, b, gamma, t):
    """One call of dysts' ``BlinkingVortexMap._rhs`` with vortex ``b`` on all rows at once: its own
    ``make_parameters`` and ``root``. dysts solves ``root(qq) = 0`` by ``fsolve`` row by row from 0.01;
    ``root`` is ``qq - c sin(qq) - d`` with ``0 <= c < 1``, increasing, so its one root is found here
    by Newton's method on all rows, with ``c`` and ``d`` read off ``root`` at 0 and pi/2."""
    cls = type(_dysts_map("BlinkingVortexMap"))
    lam2, lam, etac, rho = cls.make_parameters.py_func(rt, tt, a, b, t)
    at_zero = cls.root.py_func(0.0, t, rt, tt, lam2, lam, etac, rho, gamma)
    at_quarter = cls.root.py_func(0.5 * math.pi, t, rt, tt, lam2, lam, etac, rho, gamma)
    c, d = 0.5 * math.pi - at_quarter + at_zero, -at_zero
    qq = np.full_like(rt, 0.01)
    for _ in range(50):
        delta = (qq - c * np.sin(qq) - d) / (1.0 - c * np.cos(qq))
        qq = qq - delta
        if not np.any(np.abs(delta) > 1e-15 * (1.0 + np.abs(qq))):
            break
    rout = np.sqrt(rho ** 2 + etac ** 2 + 2 * rho * etac * np.cos(qq))
    thout = np.arctan2(rho * np.sin(qq), etac + rho * np.cos(qq))
    return rout, thout


class DystsMap(ControlledMap):
    """A map of ``dysts.maps`` with an additive input on coordinate ``j`` (:data:`ACTUATORS`):

    ``x_{k+1} = F(x_k) + g u_k e_j``

    ``F`` is dysts' ``_rhs`` with its published parameters, evaluated on all rows at once (numpy, not
    its numba build, which would compile on first use). dysts' ``BlinkingVortexMap`` flips the sign of
    its attribute ``b`` at every call, but its ``rhs`` reads the parameters from ``param_list``, which
    the flip leaves alone: dysts steps the map of the one vortex ``b = 0.5`` at every call, and so does
    this plant (equal to dysts' ``rhs`` to 1e-13). The input gain defaults to the rule of
    :func:`map_settings`.
    """

    input_dim = 1

    def __init__(self, map_name: str = "Henon", input_gain: float | None = None, coordinate: int | None = None):
        self.map_name = _check_name(map_name)
        self.dysts_parameters = _dysts_parameters(map_name)
        self.state_dim = int(len(np.atleast_1d(_dysts_map(map_name).ic)))
        self.coordinate = ACTUATORS[map_name][0] if coordinate is None else int(coordinate)
        if not 0 <= self.coordinate < self.state_dim:
            raise ValueError(f"coordinate must lie in [0, {self.state_dim}); got {coordinate!r}")
        if input_gain is None:
            input_gain = map_settings(map_name)["input_gain"]
        check_finite(input_gain=input_gain)
        self.input_gain = float(input_gain)
        self.name = f"dysts:{map_name}"

    def uncontrolled(self, x: np.ndarray) -> np.ndarray:
        """dysts' map ``F`` on rows ``x`` (N, n)."""
        with np.errstate(all="ignore"):
            if self.map_name == "BlinkingVortexMap":
                out = _vortex_rhs(x[:, 0], x[:, 1], *self.dysts_parameters)
            else:
                rhs = type(_dysts_map(self.map_name))._rhs.py_func
                out = rhs(*x.T, *self.dysts_parameters)
            if self.state_dim == 1:
                return np.asarray(out, dtype=float).reshape(-1, 1)
            return np.stack([np.broadcast_to(np.asarray(v, dtype=float), (len(x),)) for v in out], axis=1)

    def _step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        out = self.uncontrolled(x)
        out[:, self.coordinate] += self.input_gain * u[:, 0]
        return out

    def true_fixed_points(self) -> np.ndarray:
        """Ground truth for checking only: :func:`true_fixed_points` of the uncontrolled map."""
        return true_fixed_points(self.map_name)

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """Ground truth for checking: central finite differences of ``F`` at ``x`` of shape (n,)."""
        return _jacobian(self.uncontrolled, np.asarray(x, dtype=float).reshape(-1))

    def parameters(self) -> dict:
        return {"map_name": self.map_name, "input_gain": self.input_gain, "coordinate": self.coordinate}

    def compiled_form(self) -> CompiledForm | None:
        """None: the compiled engine does not know dysts' maps; they train on the reference engine."""
        return None


# ------------------------------------------------------------------------- settings of a new map
def attractor(name: str, starts: int = 200, burn_in: int = 1000, steps: int = 200, seed: int = 0) -> np.ndarray:
    """States of the uncontrolled map on its attractor, shape (starts * steps, n): orbits from dysts'
    initial condition perturbed by 1e-3 (seed ``seed``), after ``burn_in`` steps. Rows that left
    every bound (non-finite) are kept as they are."""
    plant = DystsMap(name, input_gain=0.0)
    ic = np.atleast_1d(np.asarray(_dysts_map(name).ic, dtype=float))
    x = ic + 1e-3 * np.random.default_rng(seed).standard_normal((starts, plant.state_dim))
    for _ in range(burn_in):
        x = plant.step(x)
    record = np.empty((steps, starts, plant.state_dim))
    for k in range(steps):
        x = plant.step(x)
        record[k] = x
    return record.reshape(-1, plant.state_dim)


@functools.lru_cache(maxsize=None)
def _settings(name: str) -> tuple:
    points = attractor(name)
    finite = points[np.all(np.isfinite(points), axis=1)]
    ic = np.atleast_1d(np.asarray(_dysts_map(name).ic, dtype=float))
    if len(finite) < len(points) // 2:
        span = np.ones_like(ic)     # most orbits diverge: the units of dysts' own state
    else:
        span = np.quantile(finite, 0.995, axis=0) - np.quantile(finite, 0.005, axis=0)
        span = np.where(span > 0, span, 1.0)
    largest = float(span.max())
    half_width = HALF_WIDTH_SHARE * largest
    return (tuple((ic - 0.01 * span).tolist()), tuple((ic + 0.01 * span).tolist()), half_width,
            GAIN_PER_HALF_WIDTH * half_width, EPS_PER_HALF_WIDTH * half_width, largest,
            float(len(points) - len(finite)) / len(points))


def map_settings(name: str) -> dict:
    """The settings of map ``name`` by the rules of the module's table, from its uncontrolled orbit:
    ``init_low``, ``init_high``, ``region_half_width``, ``input_gain``, ``eps`` (plant units), and for
    the record the attractor's largest extent ``extent`` and the share of orbits that left every
    bound, ``diverged``."""
    low, high, half_width, gain, eps, extent, diverged = _settings(_check_name(name))
    return dict(init_low=low, init_high=high, region_half_width=half_width, input_gain=gain, eps=eps,
                extent=extent, diverged=diverged)


# ----------------------------------------------------------------------- ground truth (checking)
def _jacobian(f, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    n = len(x)
    h = h * np.maximum(1.0, np.abs(x))
    rows = np.concatenate([x + np.diag(h), x - np.diag(h)])
    out = f(rows)
    return ((out[:n] - out[n:]) / (2 * h)[:, None]).T


def true_fixed_points(name: str, starts: int = 400, seed: int = 0) -> np.ndarray:
    """Ground truth for checking only: the distinct fixed points ``F(x*) = x*`` that Newton's method
    (finite-difference Jacobian on dysts' equations) reaches from ``starts`` states of the attractor
    and its bounding box, to ``|F(x*) - x*| <= 1e-12`` (1e-12 relative, for large states); the
    point nearest the attractor's mean first. Shape (F, n); (0, n) where Newton finds none."""
    return _true_fixed_points(_check_name(name), int(starts), int(seed)).copy()


@functools.lru_cache(maxsize=None)
def _true_fixed_points(name: str, starts: int, seed: int) -> np.ndarray:
    plant = DystsMap(name, input_gain=0.0)
    points = attractor(name, starts=50, steps=100)
    points = points[np.all(np.isfinite(points), axis=1)]
    n = plant.state_dim
    if len(points) == 0:
        return np.empty((0, n))
    rng = np.random.default_rng(seed)
    low, high = np.quantile(points, 0.005, axis=0), np.quantile(points, 0.995, axis=0)
    guesses = np.concatenate([points[rng.choice(len(points), starts // 2)],
                              rng.uniform(low, high, (starts - starts // 2, n))])
    found = []
    with np.errstate(all="ignore"):
        for x in guesses:
            for _ in range(60):
                residual = plant.uncontrolled(x[None, :])[0] - x
                if not np.all(np.isfinite(residual)):
                    break
                if np.abs(residual).max() <= 1e-12 * max(1.0, np.abs(x).max()):
                    found.append(x.copy())
                    break
                J = _jacobian(plant.uncontrolled, x) - np.eye(n)
                try:
                    x = x - np.linalg.solve(J, residual)
                except np.linalg.LinAlgError:
                    break
                if not np.all(np.isfinite(x)) or np.abs(x).max() > 1e6:
                    break
    distinct: list[np.ndarray] = []
    for x in found:
        if all(np.abs(x - y).max() > 1e-7 * max(1.0, np.abs(y).max()) for y in distinct):
            distinct.append(x)
    if not distinct:
        return np.empty((0, n))
    distinct = np.array(distinct)
    order = np.argsort(np.linalg.norm(distinct - points.mean(axis=0), axis=1), kind="stable")
    return distinct[order]


def multipliers(name: str, point: ArrayLike) -> np.ndarray:
    """Ground truth for checking: the eigenvalues of ``dF/dx`` at ``point`` (central finite
    differences on dysts' equations), ordered by decreasing modulus."""
    values = np.linalg.eigvals(DystsMap(name, input_gain=0.0).jacobian(np.asarray(point, dtype=float)))
    return values[np.argsort(-np.abs(values), kind="stable")]


# ------------------------------------------------------------------------------ the chapter's row
def nonsmooth(name: str, point: ArrayLike) -> bool:
    """Whether dysts' map is not differentiable at ``point``: its finite-difference Jacobians with
    steps 1e-5 and 1e-7 differ by more than 1e-3 (relative), as across a kink, a floor or a modulo."""
    plant = DystsMap(name, input_gain=0.0)
    point = np.asarray(point, dtype=float)
    with np.errstate(all="ignore"):
        wide, narrow = _jacobian(plant.uncontrolled, point, 1e-5), _jacobian(plant.uncontrolled, point, 1e-7)
    return not bool(np.all(np.isfinite(wide)) and np.all(np.isfinite(narrow))
                    and np.abs(wide - narrow).max() <= 1e-3 * max(1.0, np.abs(wide).max()))


def best_dfc_gain(A: np.ndarray, B: np.ndarray, rng: np.random.Generator,
                  tries: int = 8) -> tuple[np.ndarray | None, float]:
    """The delayed-feedback gain of least spectral radius of the linearised loop found by Nelder–Mead
    from ``tries`` random gains (the model is needed for it), and that radius."""
    from scipy.optimize import minimize

    from .baselines import dfc_spectral_radius

    n = A.shape[0]
    scale = 1.0 / max(float(np.abs(B).max()), 1e-300)
    best_K, best = None, np.inf
    for _ in range(tries):
        start = rng.normal(0.0, scale, n)
        fit = minimize(lambda k: dfc_spectral_radius(A, B, k[None, :]), start, method="Nelder-Mead",
                       options=dict(xatol=1e-8 * scale, fatol=1e-10, maxiter=400))
        if fit.fun < best:
            best, best_K = float(fit.fun), fit.x[None, :]
    return best_K, best
