"""Ours: many controllers side by side, as one :class:`~chaos_naf.paper.evaluation.ControlLaw`.

:class:`ControllerBank` runs E controllers on E blocks of B starts in one batched loop of
:func:`~chaos_naf.paper.evaluation.closed_loop`: all 100 learners of a training run, or OGY and
delayed feedback for many gains, from the same starts. :func:`bank_over_starts` is the chapters'
common use: every controller of a list from the same starts, results per controller.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np

from ..paper.controller import Controller
from ..paper.evaluation import inputs_of
from ..paper.network import numpy_policy
from ..base.validation import check_states
from .baselines import DelayedFeedbackController, OGYController
from .robustness import perturbed_closed_loop

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    from ..paper.systems import ControlledMap

__all__ = ["ControllerBank", "bank_over_starts"]


class ControllerBank:
    """E controllers side by side: states of shape (E·B, n) are E blocks of B, block i goes to
    controller i, and the inputs come back as (E·B, m). Lets :func:`closed_loop` run, e.g., all 100
    learners of a training run from the same grid of starts in one batched loop.

    Members of one kind are evaluated together: :class:`OGYController` and
    :class:`DelayedFeedbackController` with stacked gains, and trained
    :class:`~chaos_naf.paper.controller.Controller` objects of one architecture and region with stacked
    weights (batched matrix products over the states inside D only; the arithmetic of
    ``Controller.inputs``, equal to it up to float32 rounding). Any other mix is called block by
    block. :meth:`select` gives the inputs of a subset of the rows, for :func:`closed_loop`.
    """

    def __init__(self, controllers: Sequence):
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
        self.stateful = any(c.stateful for c in self.controllers)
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
            precisions = {c.precision for c in self.controllers}
            if len(shapes) == 1 and len(regions) == 1 and len(scales) == 1 and len(precisions) == 1:
                self._kind = "naf"
                self._dtype = np.float32 if first.precision == "float32" else np.float64
                params = [[p.astype(self._dtype) for p in c.params] for c in self.controllers]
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
            stacked_biases = [b[:, None, :] for b in biases]     # (E, 1, out), to broadcast over states
            E, region, mu_scale = self.size, self._region, self._mu_scale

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
                    h = np.zeros((len(group), max(2, int(counts[group].max())), n), dtype=self._dtype)
                    h[where] = s[idx[rows]]
                    if len(group) == E:
                        layers, offset = list(zip(weights, stacked_biases)), bias
                    else:
                        layers, offset = [(W[group], b[group]) for W, b in zip(weights, stacked_biases)], bias[group]
                    mu = numpy_policy(layers, h, mu_scale, m, tanh_dtype=np.float64) - offset[:, None, :]
                    u[idx[rows]] = mu[where]
                return u
            return naf
        raise AssertionError(self._kind)

    def _blocks(self, x) -> np.ndarray:
        x = check_states(x, self.state_dim)
        if len(x) % self.size:
            raise ValueError(f"{len(x)} states do not split into {self.size} equal blocks")
        return x.reshape(self.size, -1, self.state_dim)

    def reset(self, x0: np.ndarray) -> None:
        """Reset every stateful member with its own block of ``x0`` (E·B, n)."""
        blocks = self._blocks(x0)
        if self._kind == "dfc":
            self._previous = blocks.copy()
            return
        for controller, block in zip(self.controllers, blocks):
            if controller.stateful:
                controller.reset(block)

    def __call__(self, x: np.ndarray) -> np.ndarray:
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
            u = np.stack([inputs_of(c, block) for c, block in zip(self.controllers, blocks)])
            return u.reshape(E * B, self.input_dim)
        if B not in self._full:
            self._full = {B: self._row_kernel(np.repeat(np.arange(E), B))}
        return self._full[B](blocks.reshape(E * B, n))

    def select(self, rows: np.ndarray, n_rows: int) -> Callable[[np.ndarray], np.ndarray]:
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
                u[where] = inputs_of(controller, x[where])
            return u
        return loop




def bank_over_starts(system: ControlledMap, controllers: Sequence, starts: ArrayLike, steps: int, *,
                     target: ArrayLike | None, tolerance: float = 1e-3,
                     settle_window: int | None = None, settle_tol: float = 1e-7, noise_sigma: float = 0.0,
                     rng: np.random.Generator | None = None, u_max: float | None = None) -> dict:
    """Every controller of ``controllers`` from the same starts (B, n), in one batched
    :func:`~chaos_naf.paper.evaluation.closed_loop` of a :class:`ControllerBank`: the loop's
    measurements as arrays (members, B, ...). ``settle_window`` is used only where every member is
    stateless (a delayed-feedback member runs every step) and there is no observation noise.

    ``noise_sigma`` (with ``rng``) and ``u_max`` perturb the loop of the whole bank as
    :func:`~chaos_naf.ours.robustness.perturbed_closed_loop` does (one noise draw per row of the
    E·B rows and step); with their defaults the loop is ``closed_loop`` itself."""
    bank = ControllerBank(controllers)
    starts = np.asarray(starts, dtype=float)
    window = None if bank.stateful or noise_sigma > 0 else settle_window
    loop = perturbed_closed_loop(system, bank, np.tile(starts, (len(bank), 1)), steps, target=target,
                                 noise_sigma=noise_sigma, rng=rng, u_max=u_max, tolerance=tolerance,
                                 settle_window=window, settle_tol=settle_tol)
    return {key: value.reshape(len(bank), len(starts), *value.shape[1:]) for key, value in loop.items()}
