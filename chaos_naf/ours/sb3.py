"""Ours, not the paper's: Stable-Baselines3's TD3 and SAC on the paper's task, as a reader would try.

Everything of the agents is SB3's own (``stable-baselines3`` 2.x, CPU torch); this module only

* builds the agents' settings from a :class:`~chaos_naf.Config` (:func:`sb3_settings`): the
  paper's network size, update ratio, step size, minibatch, soft update, discount, buffer and
  exploration scale where SB3 has the knob (``"paper"``), or SB3's defaults (``"default"``);
* trains one learner of a seed on ``"chaos_naf/GumowskiMira-v0"``, keeping its deterministic
  actor at evenly spaced budgets (:func:`train_learner`). The environment's resets start from the
  paper's start distribution, drawn in batches (:class:`PreparedStarts`);
* turns trained actors back into the package's objects (:class:`SB3Actors`): a network with
  ``n_learners`` and ``act(s, precision)``, which the model-free fixed-point probe of
  :func:`~chaos_naf.ours.fixed_point_probe.closed_loop_fixed_point` takes as it takes a NAF, and
  :class:`~chaos_naf.paper.controller.Controller` objects (``u = mu(x - x_hat_f) - bias`` inside D,
  0 outside, the NAF's greedy policy) for :func:`~chaos_naf.paper.evaluation.closed_loop`.

An actor is written in the layout of a NAF's output layer (Fig. 3: ``V``, ``mu``, ``L``), its
output in the ``mu`` column and zeros in the others, so the package's one numpy forward pass
(:func:`~chaos_naf.paper.network.numpy_policy`) and its controllers evaluate it unchanged.
Caching and evaluation are infrastructure: :mod:`chaos_naf.runs.sb3_runs`.
"""
from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any, Sequence

import gymnasium
import numpy as np

from ..paper.controller import Controller
from ..paper.env import ENV_ID
from ..paper.evaluation import random_starts
from ..paper.network import numpy_policy, tril_size

if TYPE_CHECKING:
    from numpy.typing import ArrayLike
    from stable_baselines3 import SAC, TD3

    from ..paper.config import AlgorithmConfig
    from ..paper.region import BoxRegion
    from ..paper.task import Task

__all__ = ["ALGORITHMS", "SETTINGS", "ENV_ID", "START_BATCH", "sb3_settings", "PreparedStarts", "actor_layers",
           "train_learner", "SB3Actors"]

ALGORITHMS = ("TD3", "SAC")
#: ``paper``: the paper's settings where SB3 has the knob; ``default``: SB3's own defaults.
SETTINGS = ("paper", "default")
#: Starts :class:`PreparedStarts` draws at once.
START_BATCH = 256


def _algorithm_class(algorithm: str):
    import stable_baselines3

    if algorithm not in ALGORITHMS:
        raise ValueError(f"algorithm must be one of {', '.join(ALGORITHMS)}; got {algorithm!r}")
    return getattr(stable_baselines3, algorithm)


def sb3_settings(algorithm: str, settings: str, config: AlgorithmConfig) -> dict:
    """The keyword arguments (besides env, seed, verbose, device) of the SB3 agent.

    ``paper``: the actor's and the critics' hidden layers ``config.hidden`` (3 x 32 ReLU), Adam
    step ``config.learning_rate``, minibatch ``config.batch_size``, soft update
    ``tau = config.beta``, ``gamma``, buffer size, updates from ``learning_starts`` transitions on,
    and ``config.updates_per_round`` gradient steps every ``config.update_interval`` transitions
    (the paper's I = 2 every k_p = 80). TD3 explores with the paper's OU process (theta, sigma,
    discrete steps: ``dt = 1``); SB3 adds the noise to the action scaled to [-1, 1] and clips it
    there, so sigma is divided by ``config.mu_scale`` (the paper adds it to u and does not clip).
    SAC explores by its own entropy-regularised policy (no action noise). Everything else (TD3's
    policy delay and target smoothing, SAC's automatic entropy coefficient) is SB3's default.
    ``default``: SB3's defaults (e.g. TD3 [400, 300], SAC [256, 256], one update per transition).
    The OU noise is given as ``("ou", theta, sigma)``; :func:`train_learner` builds SB3's object.
    """
    _algorithm_class(algorithm)
    if settings == "default":
        return {}
    if settings != "paper":
        raise ValueError(f"settings must be one of {', '.join(SETTINGS)}; got {settings!r}")
    kwargs = {"learning_rate": config.learning_rate, "buffer_size": config.buffer_size,
              "learning_starts": config.learning_starts, "batch_size": config.batch_size, "tau": config.beta,
              "gamma": config.gamma, "train_freq": config.update_interval,
              "gradient_steps": config.updates_per_round,
              "policy_kwargs": {"net_arch": list(config.hidden)}}
    if algorithm == "TD3":
        kwargs["action_noise"] = ("ou", config.ou_theta, config.ou_sigma / config.mu_scale)
    return kwargs


def _materialise(kwargs: dict, input_dim: int) -> dict:
    kwargs = dict(kwargs)
    if "action_noise" in kwargs:
        from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise

        _, theta, sigma = kwargs["action_noise"]
        kwargs["action_noise"] = OrnsteinUhlenbeckActionNoise(np.zeros(input_dim), np.full(input_dim, sigma),
                                                              theta=theta, dt=1.0)
    return kwargs


# ------------------------------------------------------------------------------------ the starts
class PreparedStarts(gymnasium.Wrapper):
    """The environment with its resets' starts drawn :data:`START_BATCH` at a time.

    A start is what the environment's own reset draws, the paper's start distribution: uniform in
    ``[init_low, init_high]``, ``start_burn_in`` uncontrolled steps
    (:func:`~chaos_naf.paper.evaluation.random_starts`), then uncontrolled until the state is in D.
    The environment steps one state at a time, several hundred uncontrolled steps per reset; here
    a batch of starts is stepped together and handed to ``reset`` as ``options={"x0": ...}``.
    Starts are independent draws of the same law, from a generator seeded by ``reset(seed=...)``
    (SB3 seeds its first reset with the agent's seed)."""

    def __init__(self, env: gymnasium.Env, batch: int = START_BATCH, max_entry_steps: int = 1_000_000):
        super().__init__(env)
        self.batch, self.max_entry_steps = int(batch), int(max_entry_steps)
        self._rng = np.random.default_rng()
        self._starts: list[np.ndarray] = []

    def _draw(self) -> None:
        env, config = self.env.unwrapped, self.env.unwrapped.config
        x = random_starts(env.system, [self._rng], self.batch, config.init_low, config.init_high,
                          config.start_burn_in)[0]
        outside = ~env.region.contains(x)
        for _ in range(self.max_entry_steps):
            if not outside.any():
                break
            rows = np.flatnonzero(outside)
            x[rows] = env.system.step(x[rows])
            if not np.all(np.isfinite(x[rows])):
                raise RuntimeError("the uncontrolled map diverged before it entered D; is the start box in the "
                                   "attractor's basin?")
            outside[rows] = ~env.region.contains(x[rows])
        else:
            raise RuntimeError(f"the uncontrolled map did not enter D within {self.max_entry_steps} steps")
        self._starts = list(x[::-1])

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:
            self._rng, self._starts = np.random.default_rng(seed), []
        if options and options.get("x0") is not None:
            return self.env.reset(seed=seed, options=options)
        if not self._starts:
            self._draw()
        return self.env.reset(seed=seed, options={**(options or {}), "x0": self._starts.pop()})


# ------------------------------------------------------------------------------------- the actor
def actor_layers(model: TD3 | SAC) -> list[np.ndarray]:
    """The deterministic actor of a trained SB3 TD3 or SAC model as float32 arrays
    ``[W_1, b_1, ..., W_L, b_L]`` (``W_l`` of shape (in, out)): ReLU between layers, then
    ``tanh``, which SB3 scales to the action box (``u = mu_scale tanh(·)``). SAC's deterministic
    action is the tanh of its Gaussian's mean (its ``log_std`` head is not part of it)."""
    import torch
    from stable_baselines3.sac.policies import Actor as SACActor

    actor = model.actor
    if isinstance(actor, SACActor):           # SAC: latent_pi (Linear, ReLU, ...) then mu (Linear)
        linears = [m for m in actor.latent_pi if isinstance(m, torch.nn.Linear)] + [actor.mu]
    else:                                     # TD3: mu = (Linear, ReLU, ..., Linear, Tanh)
        linears = [m for m in actor.mu if isinstance(m, torch.nn.Linear)]
    out = []
    for layer in linears:
        out += [layer.weight.detach().cpu().numpy().T.astype(np.float32).copy(),
                layer.bias.detach().cpu().numpy().astype(np.float32).copy()]
    return out


class SB3Actors:
    """E trained actors (the same architecture) as the package sees a NAF's policy.

    ``layers`` are per learner the arrays of :func:`actor_layers`, or stacked (E, in, out) and
    (E, out). They are kept in the layout of a NAF's output layer: the actor's output is the
    ``mu`` column of a last layer whose ``V`` and ``L`` columns are zero.

    * :meth:`act` — ``mu(s) = mu_scale tanh(·)`` for transformed states (E, B, n) or (E, n), no
      gating, in float32 (the network's own precision; tanh in float64, as a controller) or float64
      (the same weights in double precision), as :meth:`~chaos_naf.paper.network.NAFEnsemble.act`:
      what :func:`~chaos_naf.ours.fixed_point_probe.closed_loop_fixed_point` probes;
    * :meth:`controllers` — one :class:`~chaos_naf.paper.controller.Controller` per learner, the
      greedy policy ``mu(x - x_hat_f) - bias`` in D and 0 outside, for ``closed_loop`` (batched by
      :class:`~chaos_naf.ours.bank.ControllerBank`).
    """

    def __init__(self, layers: Sequence[np.ndarray] | Sequence[Sequence[np.ndarray]], mu_scale: float,
                 input_dim: int = 1):
        if len(layers) and isinstance(layers[0], np.ndarray):      # stacked
            stacked = [np.asarray(p, dtype=np.float32) for p in layers]
        else:
            learners = [[np.asarray(p, dtype=np.float32) for p in learner] for learner in layers]
            if not learners:
                raise ValueError("SB3Actors needs at least one actor")
            stacked = [np.stack([learner[i] for learner in learners]) for i in range(len(learners[0]))]
        if len(stacked) < 2 or len(stacked) % 2:
            raise ValueError(f"layers must be pairs (W, b); got {len(stacked)} arrays")
        self.input_dim, self.mu_scale = int(input_dim), float(mu_scale)
        if stacked[-1].shape[-1] == self.input_dim:                  # the actor's own last layer: to NAF's layout
            W, b = stacked[-2], stacked[-1]
            width = 1 + self.input_dim + tril_size(self.input_dim)
            W_naf = np.zeros((*W.shape[:-1], width), dtype=np.float32)
            b_naf = np.zeros((*b.shape[:-1], width), dtype=np.float32)
            W_naf[..., 1:1 + self.input_dim], b_naf[..., 1:1 + self.input_dim] = W, b
            stacked = stacked[:-2] + [W_naf, b_naf]
        self.params = stacked                       #: [W (E, in, out), b (E, out), ...] in NAF's layout
        self.n_learners = int(stacked[0].shape[0])
        self.state_dim = int(stacked[0].shape[1])
        self._layers = {"float32": [(W, b[:, None, :]) for W, b in zip(stacked[0::2], stacked[1::2])],
                        "float64": [(W.astype(np.float64), b[:, None, :].astype(np.float64))
                                    for W, b in zip(stacked[0::2], stacked[1::2])]}

    def __len__(self) -> int:
        return self.n_learners

    def act(self, s: np.ndarray, precision: str = "float32", learners: np.ndarray | None = None) -> np.ndarray:
        """``mu(s)`` of every learner: ``s`` (E, n) → (E, m) or (E, B, n) → (E, B, m); with
        ``learners`` (sorted indices), of those learners only, ``s`` holding their states (an
        :class:`~chaos_naf.paper.evaluation.EnsembleAct`)."""
        if precision not in self._layers:
            raise ValueError(f"precision must be 'float32' or 'float64'; got {precision!r}")
        s = np.asarray(s)
        single = s.ndim == 2
        h = (s[:, None, :] if single else s).astype(np.float32 if precision == "float32" else np.float64)
        layers = self._layers[precision]
        if learners is not None:
            rows = np.asarray(learners, dtype=np.int64)
            layers = [(W[rows], b[rows]) for W, b in layers]
        mu = numpy_policy(layers, h, self.mu_scale, self.input_dim, tanh_dtype=np.float64)
        return mu[:, 0] if single else mu

    def of_learners(self, rows: Sequence[int]) -> "SB3Actors":
        """The actors ``rows`` alone (actor ``rows[j]`` in row j), with the same numbers for each."""
        rows = np.asarray(list(rows), dtype=np.int64)
        return SB3Actors([p[rows] for p in self.params], self.mu_scale, self.input_dim)

    def learner(self, i: int) -> list[np.ndarray]:
        """Learner ``i``'s weights in NAF's layout, ``[W0 (in, out), b0 (out,), ...]``."""
        return [p[i] for p in self.params]

    def controllers(self, region: BoxRegion, bias: ArrayLike | None = None,
                    precision: str = "float32") -> list[Controller]:
        """One :class:`~chaos_naf.paper.controller.Controller` per learner on ``region``, with
        ``bias`` (E, m) subtracted (e.g. a :class:`~chaos_naf.ours.fixed_point_probe.FixedPointProbe`'s)."""
        bias = np.zeros((self.n_learners, self.input_dim)) if bias is None else np.asarray(bias, dtype=float)
        return [Controller(self.learner(i), self.mu_scale, region, bias=bias[i], precision=precision)
                for i in range(self.n_learners)]


# -------------------------------------------------------------------------------------- training
def _checkpoint_callback(at: Sequence[int]):
    """An SB3 callback that keeps the actor after each of the numbers of transitions ``at``."""
    from stable_baselines3.common.callbacks import BaseCallback

    class Checkpoints(BaseCallback):
        def __init__(self):
            super().__init__(verbose=0)
            self.at, self.kept, self.episodes = list(at), [], 0

        def _on_step(self) -> bool:
            self.episodes += int(np.sum(self.locals.get("dones", [False])))
            if self.at and self.num_timesteps >= self.at[0]:
                self.at.pop(0)
                self.kept.append(actor_layers(self.model))
            return True
    return Checkpoints()


def train_learner(algorithm: str, settings: str, config: AlgorithmConfig, task: Task, seed: int, transitions: int,
                  checkpoints: int = 8) -> dict:
    """One SB3 learner of ``seed`` for ``transitions`` environment steps (stored transitions, all
    inside D: the environment ends an episode when the state leaves D; the next one starts from a
    fresh start of :class:`PreparedStarts`), on one torch thread. Returns arrays: the final actor
    (``p0, p1, ...``, :func:`actor_layers`), the actor after each of ``checkpoints`` evenly spaced
    budgets (``c0, c1, ...`` of shape (C, ...), ``checkpoint_steps``), ``wall_s``, ``episodes``
    and ``predict_error``, the largest difference between :meth:`SB3Actors.act` and SB3's own
    ``predict`` on an 11 x 11 grid over D' (a check of the adapter)."""
    import torch
    from stable_baselines3.common.logger import Logger

    threads = torch.get_num_threads()
    torch.set_num_threads(1)   # tiny networks: more threads only contend
    try:
        started = time.perf_counter()
        env = PreparedStarts(gymnasium.make(ENV_ID, config=config, task=task))
        m = task.system.input_dim
        model = _algorithm_class(algorithm)("MlpPolicy", env, seed=int(seed), verbose=0, device="cpu",
                                            **_materialise(sb3_settings(algorithm, settings, config), m))
        # SB3's default logger makes a folder /tmp/SB3-<date> per learner and leaves it there
        model.set_logger(Logger(folder=None, output_formats=[]))
        at = [int(round(transitions * (c + 1) / checkpoints)) for c in range(checkpoints)]
        callback = _checkpoint_callback(at)
        model.learn(total_timesteps=int(transitions), callback=callback, progress_bar=False)
        wall = time.perf_counter() - started
        final = actor_layers(model)
        while len(callback.kept) < checkpoints:   # the last checkpoint is the final actor
            callback.kept.append(final)
        low, high = env.observation_space.low, env.observation_space.high
        grid = np.stack(np.meshgrid(*[np.linspace(a, b, 11) for a, b in zip(low, high)]), -1).reshape(-1, len(low))
        predicted, _ = model.predict(grid.astype(np.float32), deterministic=True)
        ours = SB3Actors([final], float(config.mu_scale), m).act(grid[None].astype(np.float32))[0]
        env.close()
    finally:
        torch.set_num_threads(threads)
    out = {"checkpoint_steps": np.array(at), "wall_s": np.array(wall), "episodes": np.array(callback.episodes),
           "predict_error": np.array(np.abs(predicted - ours).max())}
    for i, p in enumerate(final):
        out[f"p{i}"] = p
        out[f"c{i}"] = np.stack([kept[i] for kept in callback.kept])
    return out
