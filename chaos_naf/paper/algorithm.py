"""Algorithm 1 (continuous deep Q-learning for chaos control) for E learners in lock-step.

The loop of :func:`train` holds only the algorithm. What a method built on it adds during training
(our restarts, a progress log) enters through ``hooks`` called at the end of every behaviour
(:class:`BehaviourHook`); what it adds afterwards (our bias removal) works on the returned
:class:`TrainingResult`. The registry of methods is :mod:`chaos_naf.ours.methods`. Where the greedy
evaluations are computed is :class:`Evaluations`' business: here by default, or in a second process
while the next behaviour trains (:class:`chaos_naf.runs.parallel.EvaluationProcess`).
"""
from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Iterable, Iterator, NamedTuple, Sequence

import numpy as np
import torch
from tqdm import tqdm

from .buffer import Batch, ReplayBuffers
from .config import AlgorithmConfig
from .evaluation import (GreedyPolicy, closed_loop, greedy_inputs, closed_loop_metrics, grid_over_region, random_starts,
                         true_fixed_points_or_none)
from .network import NAFEnsemble
from .noise import ou_paths
from .region import BoxRegion
from .task import Task, make_task
from ..base.validation import check_integer, resolve_device

if TYPE_CHECKING:
    from .compiled import CompiledLearners
    from .evaluation import EnsembleAct
    from .region import CycleRegion
    from .systems import ControlledMap

__all__ = ["LearnerStreams", "BatchedAdam", "flatten", "flat_views", "flat_width", "td_targets", "train", "TrainingResult", "HISTORY_KEYS", "Learners",
           "make_learners", "BehaviourEnd", "BehaviourHook", "Evaluations", "greedy_metrics", "value_extremes",
           "torch_threads_for", "behaviour_bar"]

#: Per-behaviour records, each an array of shape (M, E).
HISTORY_KEYS = ("learning_curve", "training_reward", "training_transitions", "capture_fraction",
                "final_distance_to_estimate", "final_distance_to_true_fixed_point", "steady_abs_u",
                "max_value", "max_P", "td_loss")


class LearnerStreams:
    """Independent random streams of one learner, all spawned from its seed: network initialisation,
    starts, exploration noise, replay sampling, evaluation starts and the self-check of the
    ``bias-removal`` method. Nothing a learner draws
    depends on another learner, so learner i's run does not depend on E."""

    NAMES = ("init", "start", "noise", "replay", "eval", "check")

    def __init__(self, seed: int):
        self.seed = check_integer("a seed", seed, 0)
        children = np.random.SeedSequence(self.seed).spawn(len(self.NAMES))
        for name, child in zip(self.NAMES, children):
            setattr(self, name, np.random.Generator(np.random.PCG64(child)))


class BatchedAdam:
    """Adam (Kingma & Ba) on stacked per-learner weights, with a per-learner step count and a mask:
    a learner that does not update this round keeps its weights *and* its moments unchanged.

    The moments of all weight tensors live in one (E, P) array each (P weights per learner;
    ``exp_avg`` and ``exp_avg_sq`` are views of it in the weights' shapes), so that a step is a
    dozen operations on one array, not on every tensor: the same numbers, element by element."""

    def __init__(self, params: Sequence[torch.Tensor], lr: float, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8):
        self.params, self.lr, self.betas, self.eps = list(params), lr, betas, eps
        first = self.params[0]
        self._flat_exp_avg = torch.zeros(first.shape[0], flat_width(self.params), dtype=first.dtype,
                                         device=first.device)
        self._flat_exp_avg_sq = torch.zeros_like(self._flat_exp_avg)
        self.exp_avg = flat_views(self._flat_exp_avg, self.params)
        self.exp_avg_sq = flat_views(self._flat_exp_avg_sq, self.params)
        self.steps = torch.zeros(first.shape[0], dtype=torch.float64, device=first.device)

    @torch.no_grad()
    def step(self, grads: Sequence[torch.Tensor], active: torch.Tensor) -> None:
        beta1, beta2 = self.betas
        self.steps += active.to(self.steps.dtype)
        t = self.steps.clamp(min=1)
        correction1 = (1 - beta1 ** t).to(self.params[0].dtype).view(-1, 1)
        correction2 = (1 - beta2 ** t).to(self.params[0].dtype).view(-1, 1)
        g, m, v = flatten(grads), self._flat_exp_avg, self._flat_exp_avg_sq
        if bool(active.all()):      # the usual case: the same numbers without the masks
            m.mul_(beta1).add_((1 - beta1) * g)
            v.mul_(beta2).add_((1 - beta2) * g * g)
            change = self.lr * ((m / correction1) / ((v / correction2).sqrt() + self.eps))
        else:
            mask = active.view(-1, 1)
            m.copy_(torch.where(mask, beta1 * m + (1 - beta1) * g, m))
            v.copy_(torch.where(mask, beta2 * v + (1 - beta2) * g * g, v))
            update = (m / correction1) / ((v / correction2).sqrt() + self.eps)
            change = torch.where(mask, self.lr * update, torch.zeros_like(update))
        for p, delta in zip(self.params, flat_views(change, self.params)):
            p.sub_(delta)

    @torch.no_grad()
    def reset(self, rows: Sequence[int]) -> None:
        """Forget the moments and step counts of the learners ``rows`` (a fresh optimiser for them)."""
        rows = list(rows)
        self._flat_exp_avg[rows] = 0.0
        self._flat_exp_avg_sq[rows] = 0.0
        self.steps[rows] = 0.0


def flat_width(tensors: Sequence[torch.Tensor]) -> int:
    """P: the number of entries per learner of stacked tensors (E, ...) together."""
    return sum(t[0].numel() for t in tensors)


def flatten(tensors: Sequence[torch.Tensor]) -> torch.Tensor:
    """Stacked tensors (E, ...) side by side as one (E, P) array (a copy), in their order."""
    return torch.cat([t.reshape(t.shape[0], -1) for t in tensors], dim=1)


def flat_views(flat: torch.Tensor, like: Sequence[torch.Tensor]) -> list[torch.Tensor]:
    """Views of the columns of ``flat`` (E, P) in the shapes of ``like``, the inverse of :func:`flatten`."""
    views, start = [], 0
    for t in like:
        size = t[0].numel()
        views.append(flat[:, start:start + size].view(t.shape))
        start += size
    return views


def td_targets(reward: torch.Tensor, next_value: torch.Tensor, terminal: torch.Tensor, gamma: float,
               clip: float | None = None) -> torch.Tensor:
    """Algorithm 1 line 12: ``t = r + gamma V(s'; theta_minus)``, or ``t = r`` where ``s' = s_out``
    (so ``V(s_out) = 0``); optionally clipped to ``<= clip`` (ours, not the paper's)."""
    target = reward + gamma * torch.where(terminal, torch.zeros_like(next_value), next_value)
    return target if clip is None else target.clamp(max=clip)


@dataclass
class TrainingResult:
    """What :func:`train` returns (a method may return a subclass with more per-learner records)."""

    config: AlgorithmConfig
    seeds: list
    task: Task
    network: NAFEnsemble
    history: dict               #: name → array (M, E), see HISTORY_KEYS
    final: dict                 #: name → array (E,), greedy metrics after the last behaviour
    wall_time_s: float
    #: the seed each learner's final network was trained from (a hook may restart a learner)
    trained_seeds: list | None = None
    #: (E, m) an input offset removed from the learned policy by a method built on Algorithm 1
    #: (None: the policy as learned, the paper's controller)
    bias: np.ndarray | None = None

    def __post_init__(self):
        if self.trained_seeds is None:
            self.trained_seeds = list(self.seeds)

    def learner_record(self, i: int) -> dict:
        """What a method records about learner ``i`` beyond its metrics (for files and summaries)."""
        return {"trained_seed": int(self.trained_seeds[i])}

    @property
    def controller_precision(self) -> str:
        """The precision the learners' controllers evaluate their policy in: the network's own."""
        return "float32"


class Learners:
    """The state of E learners that Algorithm 1 updates: networks, targets, optimiser, buffers, and
    the seed each learner's streams come from (``seeds``, changed by :meth:`restart`). This is the
    reference engine, torch; :class:`~chaos_naf.paper.compiled.CompiledLearners` is the compiled
    one, with the same interface (:func:`make_learners` chooses)."""

    def __init__(self, config: AlgorithmConfig, task: Task, streams: Sequence[LearnerStreams]):
        self.config, self.task, self.streams = config, task, list(streams)
        self.seeds = [s.seed for s in self.streams]
        n, m = task.region.obs_dim, task.system.input_dim   # what phi gives: the state, in D's box
        self.network = NAFEnsemble([s.init for s in streams], n, m, config.hidden, config.mu_scale, config.device)
        self._flat_target = flatten(self.network.clone_params())          # line 3, as one (E, P) array
        self.target = flat_views(self._flat_target, self.network.params)   # ... seen in the weights' shapes
        self.optimiser = BatchedAdam(self.network.params, config.learning_rate)
        self.buffers = ReplayBuffers(len(streams), config.buffer_size, n, m)  # line 1
        self.device = self.network.device

    def restart(self, rows: np.ndarray, seeds: Sequence[int]) -> None:
        """Replace learners ``rows`` by new learners of ``seeds``: fresh streams, weights, target,
        optimiser state and an empty buffer, the state of a learner of that seed starting now."""
        streams = [LearnerStreams(seed) for seed in seeds]
        for row, stream in zip(rows, streams):
            self.streams[row] = stream
            self.seeds[row] = stream.seed
        self.network.reinitialise(rows, [s.init for s in streams])
        with torch.no_grad():
            for theta, theta_minus in zip(self.network.params, self.target):
                theta_minus[list(rows)] = theta.detach()[list(rows)]
        self.optimiser.reset(rows)
        self.buffers.clear(rows)

    def load_weights(self, params: Sequence[torch.Tensor]) -> None:
        """Replace the weights (not the target weights) by ``params``, in the order and shapes of
        :attr:`NAFEnsemble.params` (a copy of the weights another process trained, to evaluate)."""
        self.network.load_learner_params(params)

    def warm_start(self, params: Sequence[torch.Tensor]) -> None:
        """Start every learner from trained weights (learning that continues on a changed plant):
        tensors in the order and shapes of :attr:`NAFEnsemble.params`, learner i in row i, copied
        into the network and the target network (line 3). Optimiser, buffers and streams stay fresh."""
        self.network.load_learner_params(params)  # checks count and shapes
        with torch.no_grad():
            self._flat_target.copy_(flatten(self.network.params))

    def _tensor(self, array: np.ndarray, dtype=torch.float32) -> torch.Tensor:
        return torch.as_tensor(array, dtype=dtype, device=self.device)

    def update(self) -> np.ndarray:
        """Lines 11–14 for every learner whose buffer holds ``learning_starts`` transitions.
        Returns each learner's TD loss (NaN for learners that did not update)."""
        config = self.config
        batch: Batch = self.buffers.sample([s.replay for s in self.streams], config.batch_size)
        active_learners = self.buffers.size >= config.learning_starts
        losses = np.full(len(self.streams), np.nan)
        if not active_learners.any():
            return losses
        active = self._tensor(active_learners, torch.bool)
        s, u, s_next = self._tensor(batch.s), self._tensor(batch.u), self._tensor(batch.s_next)
        r, terminal = self._tensor(batch.r), self._tensor(batch.terminal, torch.bool)
        with torch.no_grad():
            next_value = self.network.value(s_next, self.target)
            target = td_targets(r, next_value, terminal, config.gamma, config.td_target_clip)
        q = self.network.forward(s).q_value(u)
        loss_per_learner = ((q - target) ** 2).mean(dim=1)
        loss = (loss_per_learner * active).sum()
        grads = torch.autograd.grad(loss, self.network.params)
        self.optimiser.step(grads, active)                               # line 13
        every = bool(active_learners.all())
        with torch.no_grad():                                            # line 14, Eq. (13)
            theta_minus = self._flat_target
            soft = config.beta * flatten(self.network.params) + (1 - config.beta) * theta_minus
            theta_minus.copy_(soft if every else torch.where(active.view(-1, 1), soft, theta_minus))
        self.network.weights_changed()
        losses[active_learners] = loss_per_learner.detach().cpu().numpy()[active_learners]
        return losses

    def behaviour(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Lines 6–29: one behaviour of K transitions for every learner. Returns the summed reward
        and the count of stored transitions per learner, and the mean TD loss of its updates."""
        config, (system, region, reward, _) = self.config, self.task
        K, kp = config.steps_per_behaviour, config.update_interval
        x = random_starts(system, [s.start for s in self.streams], 1, config.init_low, config.init_high,
                          config.start_burn_in)[:, 0]                    # line 6
        delta = ou_paths([s.noise for s in self.streams], K, system.input_dim,
                         config.ou_theta, config.ou_sigma)                # line 7
        E, m = len(self.streams), system.input_dim
        reward_sum, stored, losses = np.zeros(E), np.zeros(E, dtype=np.int64), []
        s, inside = region.phi(x)                                        # lines 17–18
        for k in range(K):                                               # line 8
            if k % kp == 0:                                              # line 9
                for _ in range(config.updates_per_round):                # line 10
                    losses.append(self.update())
            # line 19, u = mu(s) + delta; line 26: no input outside D (mu only where it is used)
            u = greedy_inputs(self.network.act, s[:, None], inside[:, None], m)[:, 0] + delta[k]
            u[~inside] = 0.0
            x_next = system.step(x, u)                                   # lines 20–21
            s_next, inside_next = region.phi(x_next)                     # line 22
            r = reward(s, u, s_next, inside_next)                        # line 23
            self.buffers.add(inside, s, u, r, s_next, ~inside_next)      # line 24
            reward_sum[inside] += r[inside]
            stored += inside
            x, s, inside = x_next, s_next, inside_next                   # line 28
        if not np.all(np.isfinite(x)):
            raise FloatingPointError("a behaviour produced a non-finite state; the map diverged")
        losses = np.stack(losses)
        updated = np.isfinite(losses)
        mean_loss = np.where(updated.any(axis=0),
                             np.where(updated, losses, 0.0).sum(axis=0) / np.maximum(updated.sum(axis=0), 1), np.nan)
        return reward_sum, stored, mean_loss

    def greedy_metrics(self, count: int, generators: Sequence[np.random.Generator],
                       with_paper_start: bool = False) -> dict:
        """Greedy behaviours from ``count`` random starts per learner, plus value-function extremes."""
        metrics = greedy_metrics(self.config, self.task, self.network.act, generators, count, with_paper_start)
        metrics.update(value_extremes(self.network, self.task.region, self.config.eval_grid))
        return metrics


def make_learners(config: AlgorithmConfig, task: Task,
                  streams: Sequence[LearnerStreams]) -> Learners | CompiledLearners:
    """The learners of a training on the engine :func:`~chaos_naf.paper.compiled.resolve_engine`
    picks for ``config.engine`` and the task's plant (the line saying why, where it is not the
    one asked for, goes to the ``chaos_naf`` logger)."""
    from .compiled import LOGGER, CompiledLearners, resolve_engine

    engine, why = resolve_engine(config, task.system)
    if engine == "compiled" and not isinstance(task.region, BoxRegion):
        engine, why = "reference", (f"the compiled engine knows the box D of a fixed point only; a region of "
                                    f"kind {type(task.region).__name__} trains on the reference engine")
    if why is not None:
        LOGGER.info(why)
    return CompiledLearners(config, task, streams) if engine == "compiled" else Learners(config, task, streams)


def greedy_metrics(config: AlgorithmConfig, task: Task, act: EnsembleAct, generators: Sequence[np.random.Generator],
                   count: int, with_reference_start: bool = False) -> dict:
    """The greedy closed loop ``u = act(phi(x))`` in D, 0 outside, of E learners (``act``: (E, B, n) →
    (E, B, m)) for K steps from ``count`` random starts each (drawn from ``generators``, one per
    learner), summarised by :func:`~chaos_naf.paper.evaluation.closed_loop_metrics`; with
    ``with_reference_start``, also the final state and input from the system's reference start
    (the paper's Fig. 7 x0 on the Gumowski–Mira map; on Hénon it would diverge)."""
    system, region, reward, _ = task
    E = len(generators)
    starts = random_starts(system, generators, count, config.init_low, config.init_high, config.start_burn_in)
    policy = GreedyPolicy(act, region, E, system.input_dim)
    loop = closed_loop(system, policy, starts.reshape(-1, system.state_dim), config.steps_per_behaviour,
                       region=region, reward=reward)
    if loop.diverged.any():
        raise FloatingPointError("the closed loop produced a non-finite state")
    metrics = closed_loop_metrics(loop, region, true_points_or_none(system, region), E)
    if with_reference_start and system.reference_start is not None:
        start = np.broadcast_to(system.reference_start, (E, system.state_dim))
        paper = closed_loop(system, policy, start, config.steps_per_behaviour, region=region, reward=reward)
        if paper.diverged.any():
            raise FloatingPointError("the closed loop produced a non-finite state")
        metrics["paper_start_final_state"] = paper.final_state
        metrics["paper_start_final_input"] = paper.final_input
    return metrics


def true_points_or_none(system: ControlledMap, region: BoxRegion | CycleRegion) -> np.ndarray | None:
    """Ground truth for the metrics only: the points the loop should hold, the system's true fixed
    points, or a region's own (a periodic orbit's true points, ``region.true_points(system)``)."""
    if hasattr(region, "true_points"):
        return region.true_points(system)
    return true_fixed_points_or_none(system)


def value_extremes(network: NAFEnsemble, region: BoxRegion | CycleRegion, points: int) -> dict:
    """The largest V and the largest eigenvalue of P over a ``points`` × ``points`` grid of D', per
    learner (a region of another kind gives its own grid of observations, ``observation_grid``)."""
    grid = region.observation_grid(points) if hasattr(region, "observation_grid") else grid_over_region(region, points)
    heads = network.evaluate(np.broadcast_to(grid, (network.n_learners, *grid.shape)))
    return {"max_value": heads["value"].max(axis=1), "max_P": np.linalg.eigvalsh(heads["P"]).max(axis=(1, 2))}


class BehaviourEnd(NamedTuple):
    """What a :class:`BehaviourHook` sees at the end of behaviour ``index`` (0-based)."""

    index: int
    history: dict          #: the records so far (rows ``0..index`` filled), name → (M, E)
    metrics: dict          #: the greedy metrics just measured, name → (E,)
    learners: Learners     #: the learners themselves (a hook may :meth:`~Learners.restart` some)


class BehaviourHook:
    """What :func:`train` calls at the end of every behaviour, after its greedy evaluation: a
    subclass implements ``__call__(end)``; a plain function ``hook(end)`` serves as well.

    ``may_change_learners(index)`` says whether the hook may change the learners (restart some) at
    the end of behaviour ``index`` (0-based). True by default, and for a plain function: ``train``
    then starts behaviour ``index + 1`` only after the hook has seen behaviour ``index``. Where every
    hook says False, the next behaviour may train while the evaluation is computed elsewhere
    (:class:`Evaluations`), and the hook is called when that evaluation arrives: ``end.learners``
    may then have trained further, while ``end.metrics`` and ``end.history[.., index]`` are those of
    behaviour ``index``."""

    def __call__(self, end: BehaviourEnd) -> None:
        raise NotImplementedError

    def may_change_learners(self, index: int) -> bool:
        return True


def _may_change_learners(hook, index: int) -> bool:
    return hook.may_change_learners(index) if isinstance(hook, BehaviourHook) else True


class Evaluations:
    """The greedy evaluations of one :func:`train`: after each behaviour (``eval_starts`` starts per
    learner, :meth:`Learners.greedy_metrics`) and the final one (``final_eval_starts`` starts and
    the reference start). This class computes each at once, in this process, when it is submitted;
    a subclass may compute them elsewhere, with the same numbers
    (:class:`chaos_naf.runs.parallel.EvaluationProcess`).

    * ``submit(index)``: evaluate the learners as they are now, at the end of behaviour ``index``;
    * ``collect(through)``: the evaluations finished since the last call, oldest first, as pairs
      ``(index, metrics)``; it waits until every one up to ``through`` has finished;
    * ``final()``: the final evaluation, after every submitted one has finished;
    * ``close()``: release what it holds (called once, also after an error).

    Every evaluation draws its starts from the learners' ``eval`` streams, in this order."""

    def __init__(self, learners: Learners):
        self.learners = learners
        self._finished: list = []

    def submit(self, index: int) -> None:
        learners = self.learners
        self._finished.append((index, learners.greedy_metrics(learners.config.eval_starts,
                                                              [s.eval for s in learners.streams])))

    def collect(self, through: int) -> list:
        finished, self._finished = self._finished, []
        return finished

    def final(self) -> dict:
        learners = self.learners
        return learners.greedy_metrics(learners.config.final_eval_starts, [s.eval for s in learners.streams],
                                       with_paper_start=True)

    def close(self) -> None:
        pass


def behaviour_bar(behaviours: Iterable[int], doing: str, n_learners: int, progress: bool = True) -> tqdm:
    """The progress bar over ``behaviours`` (an iterable of behaviour numbers) of ``n_learners``
    learners stepped together: it counts behaviours, and its label says so
    (``training 2 learner(s), behaviours: 3/8``, rate in behaviours per second). ``doing`` is what
    the learners do ("training", "re-learning"); ``progress=False`` shows nothing."""
    return tqdm(behaviours, desc=f"{doing} {n_learners} learner(s), behaviours", unit="behaviour",
                disable=not progress)


@contextmanager
def torch_threads_for(config: AlgorithmConfig) -> Iterator[None]:
    """Run torch on one CPU thread inside the block (the tensors are tiny: extra threads only
    contend, 10-40x slower on a loaded machine), and restore the previous count after it."""
    threads = torch.get_num_threads()
    if resolve_device(config.device).type == "cpu":
        torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def train(config: AlgorithmConfig | None = None, seeds: Sequence[int] = (0,), *, task: Task | None = None,
          progress: bool = True, initial_params: Sequence[torch.Tensor] | None = None,
          hooks: Sequence[BehaviourHook] = (),
          evaluations: Callable[[Learners], Evaluations] = Evaluations) -> TrainingResult:
    """Algorithm 1 for ``len(seeds)`` independent learners stepped together.

    Each learner has its own network, target network, optimiser state, replay buffer, exploration
    noise, system state and random streams (:class:`LearnerStreams`); E = 1 is the ordinary run.
    After every behaviour the learners are evaluated greedily from ``config.eval_starts`` fresh
    random starts: ``history["learning_curve"]`` is the mean immediate reward of Eq. (6) over the
    transitions of those greedy behaviours that start in D (our reading of Fig. 6: "the mean of the
    immediate rewards obtained within 10800 transitions after each learning episode");
    ``history["training_reward"]`` is the other reading, the mean reward of the transitions stored
    during the exploring behaviour itself. ``hooks`` are called at the end of every behaviour.

    ``initial_params`` (for learning that continues on a changed plant) warm-starts the
    learners: weight tensors in the order and shapes of :attr:`NAFEnsemble.params`, learner i in
    row i, copied into both the network and the target network before the first behaviour. The
    optimiser state, the replay buffers and the random streams start fresh.

    ``evaluations`` makes the :class:`Evaluations` of the run from its learners: the default
    computes each evaluation here, right after its behaviour; any other gives the same result.

    This is the paper's method only; ``chaos_naf.train`` runs the method named by ``config.method``.
    """
    config = AlgorithmConfig() if config is None else config
    seeds = list(seeds)
    if len(seeds) == 0:
        raise ValueError("train needs at least one seed")
    streams = [LearnerStreams(seed) for seed in seeds]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct; got {seeds}")
    with torch_threads_for(config):
        task = task if task is not None else make_task(config)             # line 4
        return _train_ensemble(config, streams, task, progress, initial_params, hooks, evaluations)


def _train_ensemble(config: AlgorithmConfig, streams: Sequence[LearnerStreams], task: Task, progress: bool,
                    initial_params: Sequence[torch.Tensor] | None, hooks: Sequence[BehaviourHook],
                    evaluations: Callable[[Learners], Evaluations]) -> TrainingResult:
    started = time.perf_counter()
    seeds = [s.seed for s in streams]
    learners = make_learners(config, task, streams)                         # lines 1–3
    if initial_params is not None:
        learners.warm_start(initial_params)
    history = {key: np.full((config.behaviours, len(seeds)), np.nan) for key in HISTORY_KEYS}
    bar = behaviour_bar(range(config.behaviours), "training", len(seeds), progress)

    def evaluated(episode: int, metrics: dict) -> None:
        history["learning_curve"][episode] = metrics["mean_reward"]
        for key in ("capture_fraction", "final_distance_to_estimate", "final_distance_to_true_fixed_point",
                    "steady_abs_u", "max_value", "max_P"):
            if key in metrics:
                history[key][episode] = metrics[key]
        for hook in hooks:
            hook(BehaviourEnd(episode, history, metrics, learners))
        if progress:
            rewards = metrics["mean_reward"][np.isfinite(metrics["mean_reward"])]
            bar.set_postfix(capture=f"{np.mean(metrics['capture_fraction']):.2f}",
                            reward=f"{rewards.mean():.4f}" if rewards.size else "n/a")

    evaluation = evaluations(learners)
    try:
        for episode in bar:                                                 # line 5
            reward_sum, stored, loss = learners.behaviour()
            history["training_reward"][episode] = np.where(stored > 0, reward_sum / np.maximum(stored, 1), np.nan)
            history["training_transitions"][episode] = stored
            history["td_loss"][episode] = loss
            evaluation.submit(episode)
            # the next behaviour may start before this evaluation is done unless a hook may act on it
            acts = any(_may_change_learners(hook, episode) for hook in hooks)
            for index, metrics in evaluation.collect(episode if acts else episode - 1):
                evaluated(index, metrics)
        for index, metrics in evaluation.collect(config.behaviours - 1):
            evaluated(index, metrics)
        final = evaluation.final()
    finally:
        evaluation.close()
    return TrainingResult(config, seeds, task, learners.network, history, final, time.perf_counter() - started,
                          trained_seeds=list(learners.seeds))
