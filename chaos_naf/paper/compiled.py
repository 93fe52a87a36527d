"""The compiled engine: E learners of Algorithm 1 whose behaviours and greedy evaluations run in
the kernels of :mod:`chaos_naf.paper.kernels`, on every core.

:class:`CompiledLearners` is what :class:`~chaos_naf.paper.algorithm.Learners` (the torch
reference) is, for :func:`~chaos_naf.paper.algorithm.train`, its hooks and its evaluations: the
same streams per learner (``LearnerStreams``), the same initial weights, the same starts and
exploration noise, the same Adam, buffer and evaluation. What differs is the rounding of the
network's products (another order of the sums) and how the replay minibatches are drawn (uniform
numbers from the learner's replay stream, turned into slots in the kernel), so a run's numbers are
its own: within this engine they are bitwise reproducible for any number of threads, and against
the reference equivalent in distribution (``benchmarks/equivalence.py``).

:func:`resolve_engine` says which engine a configuration and plant train on: the compiled one
for the maps the package ships (``ControlledMap.compiled_form``) on the CPU, else the reference.
"""
from __future__ import annotations

import logging
import math
import os
from contextlib import contextmanager
from typing import TYPE_CHECKING, Iterator, Sequence

import numpy as np

from .config import AlgorithmConfig
from .evaluation import ClosedLoop, closed_loop_metrics, grid_over_region, random_starts, true_fixed_points_or_none
from .network import NAFEnsemble
from .noise import ou_paths
from .systems import CompiledForm, ControlledMap
from .task import Task

if TYPE_CHECKING:
    import torch
    from numpy.typing import DTypeLike

__all__ = ["CompiledLearners", "CompiledEnsemble", "ensemble_for", "resolve_engine", "kernel_threads", "param_layout",
           "LOGGER"]

LOGGER = logging.getLogger("chaos_naf")

_KINDS = {"gumowski-mira": 0, "henon": 1, "logistic": 2}
_told_compiling = False


def resolve_engine(config: AlgorithmConfig, system: ControlledMap) -> tuple[str, str | None]:
    """``(engine, why)``: the engine a training of ``config`` on ``system`` runs on, and, where it
    is not the one asked for, the one line that says why."""
    if config.engine == "reference":
        return "reference", None
    if str(config.device) not in ("cpu", "cpu:0"):
        return "reference", f"the compiled engine runs on the CPU; device {config.device!r} trains on the reference engine"
    form = system.compiled_form()
    if form is None or form.kind not in _KINDS:
        return "reference", (f"the plant {system.name!r} ({type(system).__name__}) has no compiled form; "
                             "it trains on the reference engine")
    return "compiled", None


@contextmanager
def kernel_threads(count: int | None) -> Iterator[None]:
    """Run the kernels on ``count`` threads inside the block (None: as they are), then restore."""
    from . import kernels  # noqa: F401 - numba's threading layer is chosen there, before numba starts

    if count is None:
        yield
        return
    import numba

    previous = numba.get_num_threads()
    numba.set_num_threads(max(1, min(int(count), numba.config.NUMBA_NUM_THREADS)))
    try:
        yield
    finally:
        numba.set_num_threads(previous)


def param_layout(widths: Sequence[int]) -> np.ndarray:
    """(L, 4) int64: per layer the offsets of W and b in the flat weights, fan-in, fan-out."""
    rows, offset = [], 0
    for fan_in, fan_out in zip(widths[:-1], widths[1:]):
        rows.append((offset, offset + fan_in * fan_out, fan_in, fan_out))
        offset += fan_in * fan_out + fan_out
    return np.array(rows, dtype=np.int64)


def _announce_compilation(kernels) -> None:
    """One line, the first time in a process, when the kernels are not yet in numba's cache."""
    global _told_compiling
    if _told_compiling:
        return
    _told_compiling = True
    try:
        cached = os.path.exists(kernels.behaviours._cache._cache_file._index_path)
    except AttributeError:
        cached = True
    if not cached:
        LOGGER.info("compiling the engine's kernels (once, 1-2 minutes; cached for later runs)")


class CompiledLearners:
    """The state of E learners of Algorithm 1 as flat arrays, trained by the compiled kernels:
    weights, target weights and Adam's moments (E, P) in the network's precision (float32), Adam's
    step counts, the replay rings (E, slots, 2n + m + 2) float32, and each learner's streams
    (``seeds``, changed by :meth:`restart`). ``network`` is a :class:`NAFEnsemble` copy of the
    weights (for results and controllers)."""

    def __init__(self, config: AlgorithmConfig, task: Task, streams: Sequence, dtype: DTypeLike = np.float32):
        from . import kernels

        self._kernels = kernels
        _announce_compilation(kernels)
        self.config, self.task, self.streams = config, task, list(streams)
        self.seeds = [s.seed for s in self.streams]
        system = task.system
        form = system.compiled_form()
        if form is None or form.kind not in _KINDS:
            raise ValueError(f"the plant {system.name!r} has no compiled form; train it on the reference engine")
        self._plant = _plant_arguments(form, system.state_dim)
        n, m = system.state_dim, system.input_dim
        self.state_dim, self.input_dim = n, m
        self.dtype = np.dtype(dtype)
        self._widths = [n, *config.hidden, 1 + m + m * (m + 1) // 2]
        self.layout = param_layout(self._widths)
        E = len(self.streams)
        self.theta = self._fresh_weights(self.streams)
        self.target = self.theta.copy()                                     # line 3
        self.adam_m = np.zeros_like(self.theta)
        self.adam_v = np.zeros_like(self.theta)
        self.steps = np.zeros(E)
        self.capacity = int(config.buffer_size)                             # line 1
        self.buffer = np.zeros((E, min(self.capacity, 4096), 2 * n + m + 2), dtype=np.float32)
        self.size = np.zeros(E, dtype=np.int64)
        self.position = np.zeros(E, dtype=np.int64)
        hp = [config.gamma, math.inf if config.td_target_clip is None else config.td_target_clip, config.mu_scale,
              config.learning_rate, 0.9, 0.999, 1e-8, config.beta, 1 - 0.9, 1 - 0.999, 1 - config.beta]
        self.hp = np.array(hp, dtype=self.dtype)
        self.hp64 = np.array([0.9, 0.999])
        region, reward = task.region, task.reward
        self._region = (np.asarray(region.center, float), np.asarray(region.low, float),
                        np.asarray(region.high, float))
        self._reward = (np.ascontiguousarray(reward.M1, float), np.ascontiguousarray(reward.M2, float), float(reward.q))

    # ------------------------------------------------------------------------------------ weights
    def _fresh_weights(self, streams) -> np.ndarray:
        """The starting weights of learners of these streams, drawn as the reference draws them."""
        network = NAFEnsemble([s.init for s in streams], self.state_dim, self.input_dim, self.config.hidden,
                              self.config.mu_scale, "cpu")
        return np.concatenate([p.detach().numpy().reshape(len(streams), -1) for p in network.params],
                              axis=1).astype(self.dtype)

    def params(self) -> list[np.ndarray]:
        """The weights as the tensors of :attr:`NAFEnsemble.params` (copies), (E, in, out) and (E, 1, out)."""
        E, out = len(self.streams), []
        for w0, b0, fan_in, fan_out in self.layout:
            out.append(self.theta[:, w0:w0 + fan_in * fan_out].reshape(E, fan_in, fan_out).copy())
            out.append(self.theta[:, b0:b0 + fan_out].reshape(E, 1, fan_out).copy())
        return out

    @property
    def network(self) -> "CompiledEnsemble":
        """The learners' networks as a :class:`CompiledEnsemble` (a copy of the weights as they are now)."""
        import torch

        return CompiledEnsemble.from_params([torch.from_numpy(p) for p in self.params()], self.state_dim,
                                            self.input_dim, self.config.hidden, self.config.mu_scale, "cpu")

    def restart(self, rows: np.ndarray, seeds: Sequence[int]) -> None:
        """Replace learners ``rows`` by new learners of ``seeds`` (fresh streams, weights, target,
        optimiser state and an empty buffer), as :meth:`Learners.restart` does."""
        rows = [int(r) for r in rows]
        streams = [type(self.streams[row])(seed) for row, seed in zip(rows, seeds)]     # LearnerStreams
        for row, stream in zip(rows, streams):
            self.streams[row] = stream
            self.seeds[row] = stream.seed
        fresh = self._fresh_weights(streams)
        self.theta[rows] = fresh
        self.target[rows] = fresh
        self.adam_m[rows] = 0.0
        self.adam_v[rows] = 0.0
        self.steps[rows] = 0.0
        self.size[rows] = 0
        self.position[rows] = 0

    def load_weights(self, params: Sequence) -> None:
        """Replace the weights (not the target weights) by ``params``: tensors or arrays in the
        order and shapes of :attr:`NAFEnsemble.params`, as :meth:`NAFEnsemble.load_learner_params`
        checks them."""
        E = len(self.streams)
        arrays = [np.asarray(p.detach().cpu().numpy() if isinstance(p, _tensor_type()) else p) for p in params]
        expected = self.params()
        if len(arrays) != len(expected):
            raise ValueError(f"expected {len(expected)} weight tensors, got {len(arrays)}")
        for array, own in zip(arrays, expected):
            if array.shape != own.shape:
                raise ValueError(f"weight of shape {array.shape} does not fit {own.shape}")
        self.theta[:] = np.concatenate([a.reshape(E, -1) for a in arrays], axis=1).astype(self.dtype)

    def warm_start(self, params: Sequence) -> None:
        """Start every learner from trained weights (tensors or arrays in the order and shapes of
        :attr:`NAFEnsemble.params`), copied into the weights and the target weights."""
        self.load_weights(params)
        self.target[:] = self.theta

    # -------------------------------------------------------------------------------- behaviours
    def _reserve(self, transitions: int) -> None:
        """Grow the rings (by doubling, up to the capacity) so that ``transitions`` more fit."""
        needed = int(min(self.capacity, int(self.size.max(initial=0)) + transitions))
        slots = self.buffer.shape[1]
        if needed <= slots:
            return
        grown = np.zeros((self.buffer.shape[0], min(self.capacity, max(needed, 2 * slots)), self.buffer.shape[2]),
                         dtype=np.float32)
        grown[:, :slots] = self.buffer
        self.buffer = grown

    def behaviour(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Lines 6–29: one behaviour of K transitions for every learner. Returns the summed reward
        and the count of stored transitions per learner, and the mean TD loss of its updates."""
        config, system = self.config, self.task.system
        K, kp, I, batch = (config.steps_per_behaviour, config.update_interval, config.updates_per_round,
                           config.batch_size)
        x = random_starts(system, [s.start for s in self.streams], 1, config.init_low, config.init_high,
                          config.start_burn_in)[:, 0]                        # line 6
        delta = ou_paths([s.noise for s in self.streams], K, system.input_dim,
                         config.ou_theta, config.ou_sigma)                   # line 7
        rounds = (K + kp - 1) // kp * I
        draws = np.stack([s.replay.random((rounds, batch)) for s in self.streams])
        self._reserve(K)
        center, low, high = self._region
        M1, M2, q = self._reward
        x_final, reward_sum, stored, loss_sum, loss_count = self._kernels.behaviours(
            self.theta, self.target, self.adam_m, self.adam_v, self.steps, self.layout, self.input_dim, self.hp,
            self.hp64, config.td_target_clip is not None, self.buffer, self.size, self.position, self.capacity,
            np.ascontiguousarray(x, float), np.ascontiguousarray(delta, float), draws, *self._plant,
            center, low, high, M1, M2, q, K, kp, I, config.learning_starts, batch)
        if not np.all(np.isfinite(x_final)):
            raise FloatingPointError("a behaviour produced a non-finite state; the map diverged")
        mean_loss = np.where(loss_count > 0, loss_sum / np.maximum(loss_count, 1), np.nan)
        return reward_sum, stored, mean_loss

    # -------------------------------------------------------------------------------- evaluation
    def closed_loops(self, starts: np.ndarray, steps: int) -> ClosedLoop:
        """The greedy closed loops of the learners from ``starts`` (E, B, n) for ``steps`` steps, with
        the rewards of Eq. (6) (the loop of :func:`~chaos_naf.paper.evaluation.closed_loop` for a
        :class:`~chaos_naf.paper.evaluation.GreedyPolicy` on the task's region), flattened to E·B starts."""
        center, low, high = self._region
        M1, M2, q = self._reward
        E, B, n = starts.shape
        final_state, final_input, last_move, reward_sum, transitions = self._kernels.greedy_loops(
            self.theta, self.layout, self.input_dim, self.hp[2], np.ascontiguousarray(starts, float), int(steps),
            *self._plant, center, low, high, M1, M2, q)
        final_state = final_state.reshape(E * B, n)
        diverged = ~np.all(np.isfinite(final_state), axis=1)
        last_move = last_move.reshape(-1)
        last_move[diverged] = np.inf
        final_input = final_input.reshape(E * B, -1)
        return ClosedLoop(final_state, final_input, last_move, diverged, np.abs(final_input).max(axis=1),
                          reward_sum=reward_sum.reshape(-1), transitions=transitions.reshape(-1))

    def greedy_metrics(self, count: int, generators: Sequence[np.random.Generator],
                       with_paper_start: bool = False) -> dict:
        """Greedy behaviours from ``count`` random starts per learner, plus value-function extremes
        (what :meth:`Learners.greedy_metrics` measures)."""
        config, system, region = self.config, self.task.system, self.task.region
        E = len(generators)
        starts = random_starts(system, generators, count, config.init_low, config.init_high, config.start_burn_in)
        loop = self.closed_loops(starts, config.steps_per_behaviour)
        if loop.diverged.any():
            raise FloatingPointError("the closed loop produced a non-finite state")
        metrics = closed_loop_metrics(loop, region, true_fixed_points_or_none(system), E)
        if with_paper_start and system.reference_start is not None:
            start = np.broadcast_to(system.reference_start, (E, 1, system.state_dim))
            paper = self.closed_loops(start, config.steps_per_behaviour)
            if paper.diverged.any():
                raise FloatingPointError("the closed loop produced a non-finite state")
            metrics["paper_start_final_state"] = paper.final_state
            metrics["paper_start_final_input"] = paper.final_input
        metrics.update(self.value_extremes(config.eval_grid))
        return metrics

    def value_extremes(self, points: int) -> dict:
        """The largest V and the largest eigenvalue of P over a ``points`` × ``points`` grid of D'."""
        grid = grid_over_region(self.task.region, points).astype(self.dtype)
        E, m = len(self.streams), self.input_dim
        out = self._kernels.heads(self.theta, self.layout, np.ascontiguousarray(np.broadcast_to(grid, (E, *grid.shape))))
        entries = out[..., 1 + m:]
        if m == 1:
            largest = (np.exp(entries[..., 0]) ** 2).max(axis=1)
        else:
            rows, cols = np.tril_indices(m)
            L = np.zeros((*out.shape[:2], m, m), dtype=out.dtype)
            L[..., rows, cols] = entries
            diagonal = np.arange(m)
            L[..., diagonal, diagonal] = np.exp(L[..., diagonal, diagonal])
            largest = np.linalg.eigvalsh(L @ np.swapaxes(L, -1, -2)).max(axis=(1, 2))
        return {"max_value": out[..., 0].max(axis=1), "max_P": largest}


class CompiledEnsemble(NAFEnsemble):
    """The networks of learners trained by the compiled engine: a :class:`NAFEnsemble` whose
    float32 greedy policy (:meth:`act`) computes as the engine's kernels do (the same products,
    the same float32 tanh), so that a closed loop of ``GreedyPolicy(network.act, ...)`` repeats the
    engine's evaluation bit for bit. float64 and everything else are :class:`NAFEnsemble`'s."""

    def act(self, s: np.ndarray, precision: str = "float32", learners: np.ndarray | None = None) -> np.ndarray:
        if precision != "float32":
            return super().act(s, precision, learners)
        from . import kernels

        s = np.asarray(s)
        single = s.ndim == 2
        states = np.ascontiguousarray((s[:, None, :] if single else s), dtype=np.float32)
        theta = self._flat_float32()
        if learners is not None:
            theta = theta[np.asarray(learners, dtype=np.int64)]
        widths = [self.state_dim, *self.hidden, 1 + self.input_dim + self.input_dim * (self.input_dim + 1) // 2]
        mu = kernels.policies(theta, param_layout(widths), self.input_dim, np.float32(self.mu_scale), states)
        return mu[:, 0] if single else mu

    def _flat_float32(self) -> np.ndarray:
        if getattr(self, "_flat", None) is None:
            self._flat = np.ascontiguousarray(np.concatenate(
                [p.detach().cpu().numpy().reshape(self.n_learners, -1) for p in self.params], axis=1),
                dtype=np.float32)
        return self._flat

    def weights_changed(self) -> None:
        super().weights_changed()
        self._flat = None


def ensemble_for(config: AlgorithmConfig, system: ControlledMap, params: Sequence[torch.Tensor],
                 device: str | torch.device = "cpu") -> NAFEnsemble:
    """The networks ``params`` (in the order and shapes of :attr:`NAFEnsemble.params`) as the
    engine a training of ``config`` on ``system`` runs on has them: a :class:`CompiledEnsemble` on
    the compiled engine, a :class:`NAFEnsemble` on the reference one."""
    cls = CompiledEnsemble if resolve_engine(config, system)[0] == "compiled" else NAFEnsemble
    return cls.from_params(params, system.state_dim, system.input_dim, config.hidden, config.mu_scale, device)


def _tensor_type():
    """torch's tensor class (torch imported only when weights arrive as tensors)."""
    import torch

    return torch.Tensor


def _plant_arguments(form: CompiledForm, state_dim: int) -> tuple:
    """The plant arguments of the kernels: kind, parameters, rescaled, scale, centre."""
    rescaled = form.center is not None
    center = np.asarray(form.center if rescaled else np.zeros(state_dim), dtype=float)
    return (_KINDS[form.kind], np.asarray(form.params, dtype=float), rescaled, float(form.scale), center)
