"""Fixed-point estimation from uncontrolled data and the region D (Sec. II, Eq. 2–5); the region
of a period-p orbit (ours: :class:`CycleRegion`, estimated by :mod:`chaos_naf.ours.periodic`)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from .systems import ControlledMap, GumowskiMira

__all__ = ["BoxRegion", "CycleRegion", "true_orbit", "RegionEstimate", "collect_near_fixed_states", "estimate_fixed_points",
           "cluster_states"]

_NORMS = {1: 1, 2: 2, np.inf: np.inf, "inf": np.inf}


def _check_norm(p):
    if p not in _NORMS:
        raise ValueError(f"p must be 1, 2 or inf (the l_p norm of Eq. 2); got {p!r}")
    return _NORMS[p]


@dataclass(frozen=True)
class BoxRegion:
    """The region D, a box ``low <= x <= high`` centred on the estimated fixed point (Sec. II).

    The coordinate transform of Eq. (4)–(5) is ``phi(x) = x - center`` inside D and ``s_out``
    outside; :meth:`phi` returns it as a pair ``(s, inside)`` where ``s`` is only meaningful where
    ``inside`` is True (``s_out`` is the flag, not a point of R^n).
    """

    center: tuple
    low: tuple
    high: tuple

    @classmethod
    def around(cls, center: ArrayLike, half_width: ArrayLike) -> "BoxRegion":
        """``D = {x : ||x - center||_inf <= half_width}`` (Fig. 1: half-width 1)."""
        center = np.asarray(center, dtype=float).ravel()
        half = np.broadcast_to(np.asarray(half_width, dtype=float), center.shape)
        if not np.all(np.isfinite(center)):
            raise ValueError(f"the centre of D must be finite; got {center.tolist()}")
        if not np.all(np.isfinite(half)) or np.any(half <= 0):
            raise ValueError(f"the half-width of D must be positive and finite; got {half.tolist()}")
        return cls(tuple(center.tolist()), tuple((center - half).tolist()), tuple((center + half).tolist()))

    @property
    def dim(self) -> int:
        return len(self.center)

    @property
    def obs_dim(self) -> int:
        """The width of what :meth:`phi` gives the learner: the state's (a region of another kind,
        such as a periodic orbit's, may add to it)."""
        return len(self.center)

    @property
    def half_width(self) -> np.ndarray:
        return self._half.copy()

    def __post_init__(self):
        # Arrays cached once: contains() and phi() run at every step of every behaviour.
        object.__setattr__(self, "_center", np.asarray(self.center, dtype=float))
        object.__setattr__(self, "_low", np.asarray(self.low, dtype=float))
        object.__setattr__(self, "_high", np.asarray(self.high, dtype=float))
        object.__setattr__(self, "_half", (self._high - self._low) / 2.0)

    def contains(self, x: ArrayLike) -> np.ndarray:
        """Boolean mask of shape (...,) for states ``x`` of shape (..., n). Non-finite states are outside."""
        # Compare with low and high themselves: |x - mid| <= half rounds the boundary of D (which
        # belongs to D) outside for about a third of boxes. NaN compares False, so it is outside.
        x = np.asarray(x, dtype=float)
        low, high = self._low, self._high
        column = x[..., 0]
        inside = (column >= low[0]) & (column <= high[0])
        for i in range(1, len(low)):   # one column at a time: the same test, no (…, n) temporaries
            column = x[..., i]
            inside &= (column >= low[i]) & (column <= high[i])
        return inside

    def phi(self, x: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Eq. (5): ``(s, inside)`` with ``s = x - x_hat_f`` (zeros where ``x`` is outside D)."""
        x = np.asarray(x, dtype=float)
        inside = self.contains(x)
        s = x - self._center
        s[~inside] = 0.0
        return s, inside

    def to_dict(self) -> dict:
        return {"center": list(self.center), "low": list(self.low), "high": list(self.high)}

    @classmethod
    def from_dict(cls, data: dict) -> "BoxRegion":
        try:
            return cls(tuple(map(float, data["center"])), tuple(map(float, data["low"])),
                       tuple(map(float, data["high"])))
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"a region needs numeric 'center', 'low' and 'high'; got {data!r}") from error


class CycleRegion:
    """Ours, not the paper's (:mod:`chaos_naf.ours.periodic`): D for a period-p orbit, the union of
    the boxes ``||x - x_hat_i||_inf <= h`` (p of them, in the map's order), with the learner's
    observation (see that module's text).

    :meth:`phi` gives ``(obs, inside)``: ``obs = ((x - x_hat_i) / h, e_i)`` for the point i nearest
    in units of D (``e_i`` the one-hot code of i, absent for p = 1), zeros outside D."""

    def __init__(self, points: ArrayLike, half_width: ArrayLike):
        points = np.atleast_2d(np.asarray(points, dtype=float))
        half = np.broadcast_to(np.asarray(half_width, dtype=float), (points.shape[1],)).copy()
        if not np.all(np.isfinite(points)) or not np.all(np.isfinite(half)) or np.any(half <= 0):
            raise ValueError("an orbit's region needs finite points and a positive half-width")
        self.points, self.half = points, half
        self.period, self.dim = points.shape
        self.obs_dim = self.dim + (self.period if self.period > 1 else 0)
        if self.period > 1:
            gaps = np.abs(points[:, None, :] - points[None, :, :]) / half
            gaps = gaps.max(axis=-1)[~np.eye(self.period, dtype=bool)]
            if gaps.min() <= 2:
                raise ValueError("the boxes of the orbit's points overlap; choose a smaller half-width")
        self._eye = np.eye(self.period)

    def __eq__(self, other):
        return (isinstance(other, CycleRegion) and np.array_equal(self.points, other.points)
                and np.array_equal(self.half, other.half))

    def __hash__(self):
        return hash((self.points.tobytes(), self.half.tobytes()))

    def __repr__(self) -> str:
        return f"CycleRegion(points={self.points.tolist()}, half_width={self.half.tolist()})"

    def scaled(self, x: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """``(index, d)``: the nearest point i of states ``x`` (..., n) in units of D and the
        deviation ``d = (x - x_hat_i) / h`` (..., n)."""
        x = np.asarray(x, dtype=float)
        d = (x[..., None, :] - self.points) / self.half           # (..., p, n)
        with np.errstate(invalid="ignore"):
            size = np.abs(d).max(axis=-1)
        size = np.where(np.isfinite(size), size, np.inf)
        index = size.argmin(axis=-1)
        return index, np.take_along_axis(d, index[..., None, None], axis=-2)[..., 0, :]

    def contains(self, x: ArrayLike) -> np.ndarray:
        """Boolean mask (...,): the state lies in one of the boxes (non-finite states are outside)."""
        _, d = self.scaled(x)
        with np.errstate(invalid="ignore"):
            return np.all(np.abs(d) <= 1.0, axis=-1)

    def phi(self, x: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """The observation ``(obs (..., obs_dim), inside (...,))`` (zeros where outside D)."""
        index, d = self.scaled(x)
        with np.errstate(invalid="ignore"):
            inside = np.all(np.abs(d) <= 1.0, axis=-1)
        obs = np.concatenate([d, self._eye[index]], axis=-1) if self.period > 1 else d
        obs[~inside] = 0.0
        return obs, inside

    def index_of(self, obs: ArrayLike) -> np.ndarray:
        """The orbit point an observation (..., obs_dim) refers to (0 for p = 1)."""
        obs = np.asarray(obs)
        if self.period == 1:
            return np.zeros(obs.shape[:-1], dtype=int)
        return obs[..., self.dim:].argmax(axis=-1)

    def observation(self, index: ArrayLike, d: ArrayLike) -> np.ndarray:
        """The observation of deviation ``d`` (..., n, units of D) at orbit point ``index`` (...)."""
        d = np.asarray(d, dtype=float)
        if self.period == 1:
            return d.copy()
        return np.concatenate([d, self._eye[np.asarray(index)]], axis=-1)

    def distance_to_estimate(self, x: ArrayLike) -> np.ndarray:
        """The Euclidean distance (...,) of states (..., n) to the nearest ``x_hat_i``."""
        return np.linalg.norm(np.asarray(x, float)[..., None, :] - self.points, axis=-1).min(axis=-1)

    def true_points(self, system: ControlledMap) -> np.ndarray | None:
        """Ground truth for the metrics only: the true orbit near the estimate (:func:`true_orbit`)."""
        if not hasattr(system, "jacobian"):
            return None
        key = ("_truth", id(system))
        if getattr(self, "_truth_key", None) != key:
            self._truth, self._truth_key = true_orbit(system, self.points), key
        return self._truth

    def observation_grid(self, points: int) -> np.ndarray:
        """Observations over every box: a ``points``^n grid of ``[-1, 1]^n`` at each orbit point."""
        axes = [np.linspace(-1.0, 1.0, points)] * self.dim
        grid = np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="xy")], axis=1)
        return np.concatenate([self.observation(np.full(len(grid), i), grid) for i in range(self.period)])

    def observation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The bounds (obs_dim,) of an observation: the deviation in [-1, 1]^n, the code in [0, 1]^p."""
        low = np.concatenate([-np.ones(self.dim), np.zeros(self.obs_dim - self.dim)])
        return low, np.ones(self.obs_dim)

    def box_corners(self) -> tuple[np.ndarray, np.ndarray]:
        """(p, n) low and high corners of the boxes."""
        return self.points - self.half, self.points + self.half

    def to_dict(self) -> dict:
        return {"kind": "cycle", "period": self.period, "points": self.points.tolist(),
                "half_width": self.half.tolist()}

    @classmethod
    def from_dict(cls, data: dict) -> "CycleRegion":
        try:
            region = cls(np.asarray(data["points"], dtype=float), np.asarray(data["half_width"], dtype=float))
        except (KeyError, TypeError) as error:
            raise ValueError(f"an orbit's region needs 'points' and 'half_width'; got {data!r}") from error
        if int(data.get("period", region.period)) != region.period:
            raise ValueError(f"the region records period {data.get('period')!r} but {region.period} points")
        return region


def true_orbit(system: ControlledMap, guess: ArrayLike, steps: int = 50) -> np.ndarray:
    """Ground truth for checking only: Newton's method on ``F^p(x) - x = 0`` with the map's
    Jacobian (``system.jacobian``) from ``guess`` (p, n), its first point. Returns the orbit's
    points (p, n) in the map's order, starting from the one nearest to ``guess[0]``."""
    guess = np.asarray(guess, dtype=float)
    period, n = guess.shape
    x = guess[0].copy()
    for _ in range(steps):
        points, J = [x], np.eye(n)
        for _ in range(period):
            J = system.jacobian(points[-1]) @ J
            points.append(system.step(points[-1][None])[0])
        residual = points[-1] - x
        step = np.linalg.solve(J - np.eye(n), -residual)
        x = x + step
        if np.abs(step).max() <= 1e-15 * max(1.0, np.abs(x).max()):
            break
    points = [x]
    for _ in range(period - 1):
        points.append(system.step(points[-1][None])[0])
    return np.array(points)



class RegionEstimate(NamedTuple):
    """What :func:`estimate_fixed_points` found (Eq. 2–3)."""

    samples: np.ndarray        #: kept states x_bar^(l), shape (L, n)
    cluster_labels: np.ndarray #: cluster of each sample, shape (L,)
    cluster_means: np.ndarray  #: one estimate x_hat_f per cluster, most populous first, shape (C, n)
    cluster_sizes: np.ndarray  #: samples per cluster, shape (C,)
    n_observed: int            #: uncontrolled state updates observed

    @property
    def fixed_point(self) -> np.ndarray:
        """The estimate of the most populous cluster (Eq. 3)."""
        return self.cluster_means[0]

    def nearest_cluster(self, guess: ArrayLike) -> np.ndarray:
        """The cluster mean closest to ``guess``, for a caller who knows which fixed point it wants."""
        d = np.linalg.norm(self.cluster_means - np.asarray(guess, dtype=float), axis=1)
        return self.cluster_means[int(np.argmin(d))]


def collect_near_fixed_states(system: ControlledMap, *, n_initial: int, n_steps: int, eps: float,
                              p: float = 1, rng: np.random.Generator, init_low: ArrayLike, init_high: ArrayLike,
                              chunk: int = 16384) -> np.ndarray:
    """Observe uncontrolled behaviours and keep states with ``||x_{k+1} - x_k||_p < eps`` (Eq. 2).

    ``n_initial`` initial states are drawn uniformly in the box ``[init_low, init_high]`` and each
    is iterated ``n_steps`` times with ``u = 0``. Returns the kept states, shape (L, n).
    """
    norm = _check_norm(p)
    if not (np.isfinite(eps) and eps > 0):
        raise ValueError(f"eps must be a positive number; got {eps!r}")
    if int(n_initial) < 1 or int(n_steps) < 1:
        raise ValueError(f"n_initial and n_steps must be at least 1; got {n_initial!r}, {n_steps!r}")
    low = np.asarray(init_low, dtype=float)
    high = np.asarray(init_high, dtype=float)
    x0 = rng.uniform(low, high, size=(int(n_initial), system.state_dim))
    kept: list[np.ndarray] = []
    fast = isinstance(system, GumowskiMira) and norm == 1
    for start in range(0, len(x0), chunk):
        block = x0[start:start + chunk]
        if fast:
            kept.extend(_collect_fast(system, block, int(n_steps), eps))
            continue
        x = block
        for _ in range(int(n_steps)):
            x_next = system.step(x)
            keep = np.linalg.norm(x_next - x, ord=norm, axis=1) < eps
            if keep.any():
                kept.append(x[keep])
            x = x_next
    return np.concatenate(kept) if kept else np.empty((0, system.state_dim))


def _collect_fast(system: GumowskiMira, block: np.ndarray, n_steps: int, eps: float) -> list:
    """The l_1 test of Eq. (2) on the in-place iteration (same result, a few times faster)."""
    kept = []
    distance = np.empty(len(block))
    scratch = np.empty(len(block))

    def on_step(x, y, x_next, y_next):
        np.subtract(x_next, x, out=distance)
        np.abs(distance, out=distance)
        np.subtract(y_next, y, out=scratch)
        np.abs(scratch, out=scratch)
        distance.__iadd__(scratch)
        keep = distance < eps
        if keep.any():
            kept.append(np.stack([x[keep], y[keep]], axis=1))

    system.iterate_uncontrolled(block[:, 0].copy(), block[:, 1].copy(), n_steps, on_step)
    return kept


def cluster_states(samples: np.ndarray, link_distance: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Single-linkage clusters of the kept states: states closer than ``link_distance`` (chained)
    share a cluster (Sec. II: "we calculate clusters of the sampled data corresponding to the
    fixed points"). Returns ``(labels, means, sizes)`` ordered by decreasing size."""
    from scipy.cluster.hierarchy import fcluster, linkage

    if len(samples) == 0:
        raise ValueError("no state satisfied Eq. (2); observe longer or raise eps")
    if len(samples) == 1:
        labels = np.zeros(1, dtype=int)
    else:
        labels = fcluster(linkage(samples, method="single"), t=link_distance, criterion="distance") - 1
    sizes = np.bincount(labels)
    order = np.argsort(-sizes, kind="stable")
    relabel = np.empty_like(order)
    relabel[order] = np.arange(len(order))
    labels = relabel[labels]
    means = np.stack([samples[labels == c].mean(axis=0) for c in range(len(order))])
    return labels, means, sizes[order]


def estimate_fixed_points(system: ControlledMap, *, n_initial: int = 20000, n_steps: int = 4000,
                          eps: float = 0.02, p: float = 1, seed: int = 0, init_low: ArrayLike = (-3.0, -3.0),
                          init_high: ArrayLike = (3.0, 3.0), link_distance: float = 0.3,
                          max_kept: int | None = None) -> RegionEstimate:
    """Sec. II: keep near-stationary uncontrolled states (Eq. 2), cluster them and average each
    cluster (Eq. 3). Defaults: the paper's ``eps = 0.02``, ``p = 1``; the amount of data, the
    initial box and the clustering distance are not in the paper (our choices: 8·10^7 updates gave
    a few hundred kept states; [-3, 3]^2 lies in the attractor's basin). ``max_kept``: a
    ``ValueError`` where Eq. (2) keeps more states than that (``eps`` too large for the map: it no
    longer singles out near-stationary states, and clustering them would need their pairwise
    distances)."""
    rng = np.random.default_rng(seed)
    samples = collect_near_fixed_states(system, n_initial=n_initial, n_steps=n_steps, eps=eps, p=p,
                                        rng=rng, init_low=init_low, init_high=init_high)
    observed = int(n_initial) * int(n_steps)
    if max_kept is not None and len(samples) > max_kept:
        raise ValueError(f"Eq. (2) keeps {len(samples)} of {observed} states (more than {max_kept}): "
                         f"eps = {eps:g} does not single out near-stationary states")
    labels, means, sizes = cluster_states(samples, link_distance)
    return RegionEstimate(samples, labels, means, sizes, observed)
