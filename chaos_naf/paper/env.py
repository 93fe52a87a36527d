"""The paper's learning task as a :class:`gymnasium.Env` (Sec. II–IV, Algorithm 1 lines 6 and 17–29).

:class:`ControlledMapEnv` shows an agent only what Algorithm 1 shows its learner, for the task of
any controlled map (:func:`~chaos_naf.paper.task.make_task`); :class:`GumowskiMiraEnv` is the
paper's own task, the Gumowski–Mira map, with the region estimated from the config when no task is
given:

* **observation** ``s = phi(x) = x - x_hat_f`` in D' (Eq. 4–5), a float32 ``Box`` with the bounds
  of D'. The map's own state ``x`` is in ``info["x"]`` (for plots; a model-free agent ignores it).
* **action** ``u``, a float32 ``Box(-2, 2, (m,))``: the range of the paper's policy
  ``mu(s) = 2 tanh(·)`` (``Config.mu_scale``). The action is applied as given, like Algorithm 1's
  exploratory ``u = mu(s) + delta`` (Eq. 14), which may leave that range.
* **reward** Eq. (6) through the task's :class:`~chaos_naf.paper.reward.QuadraticReward`: ``-q`` when
  the state leaves D.
* **terminated** when the state leaves D (``s' = s_out``, the terminal state of Eq. 7–8); the
  observation returned then is the zero vector (``s_out`` is a flag, not a point; ``info["inside"]``
  is False). **truncated** after ``K = Config.steps_per_behaviour`` steps.
* **reset** draws a start on the attractor as :func:`chaos_naf.paper.evaluation.random_starts` does
  (uniform in ``[init_low, init_high]``, then ``start_burn_in`` uncontrolled steps) and lets the
  uncontrolled map run until the state is inside D (at most ``max_entry_steps`` steps).
  ``options={"x0": [...]}`` starts from a given state instead (e.g. the ``[0.2, 1.8]`` of Fig. 7).

``import chaos_naf`` registers ``"chaos_naf/GumowskiMira-v0"`` (this module's
:class:`GumowskiMiraEnv`) and the ids of the other maps of the package
(:mod:`chaos_naf.ours.systems_registry`), each with ``max_episode_steps`` = K of its runs.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any, Callable

import gymnasium
import numpy as np
from gymnasium import spaces

from .config import AlgorithmConfig as Config
from .evaluation import random_starts
from .task import Task, make_task
from ..base.validation import check_integer, check_real_vector

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

__all__ = ["ControlledMapEnv", "GumowskiMiraEnv", "ENV_ID"]

ENV_ID = "chaos_naf/GumowskiMira-v0"

#: Tasks already built in this process, by key (a build is deterministic), the most recent eight.
_TASKS: dict = {}


def task_once(key: tuple, build: Callable[[], Any]) -> Any:
    """``build()``, built once per process for each ``key`` (a tuple naming the builder and what
    the build depends on); the eight most recent are kept. The environments' one task cache: this
    module's, :func:`chaos_naf.ours.systems_registry.make_env`'s and
    :func:`chaos_naf.ours.periodic.make_orbit_env`'s."""
    if key not in _TASKS:
        if len(_TASKS) >= 8:
            _TASKS.pop(next(iter(_TASKS)))
        _TASKS[key] = build()
    return _TASKS[key]


class ControlledMapEnv(gymnasium.Env):
    """A controlled map restricted to the region D of ``task``, as Algorithm 1 sees it.

    ``task`` (from :func:`make_task`) gives the map, the region D and the reward; ``config``
    (default :class:`Config()`, the paper's settings) gives K, the policy's range and the start
    distribution, in the units of ``task.system``.
    """

    metadata = {"render_modes": []}

    def __init__(self, config: Config | None = None, task: Task | None = None, render_mode: str | None = None,
                 max_entry_steps: int = 1_000_000):
        if render_mode is not None:
            raise ValueError(f"{type(self).__name__} has no render modes; got render_mode={render_mode!r}")
        if config is None:
            config = Config()
        if not isinstance(config, Config):
            raise TypeError(f"config must be a chaos_naf.Config; got {type(config).__name__}")
        max_entry_steps = check_integer("max_entry_steps", max_entry_steps, 1)
        if task is None:
            task = self._default_task(config)
        if not isinstance(task, Task):
            raise TypeError(f"task must be a chaos_naf.paper.task.Task (see make_task); got {type(task).__name__}")
        self.config = config
        self.task = task
        self.system, self.region, self.reward_function = self.task.system, self.task.region, self.task.reward
        if self.system.state_dim != self.region.dim:
            raise ValueError(f"the region has {self.region.dim} dimensions but the system {self.system.state_dim}")
        if len(config.init_low) != self.system.state_dim:
            raise ValueError(f"the config's start box init_low={config.init_low!r} has {len(config.init_low)} "
                             f"dimension(s) but the system {self.system.state_dim}")
        self.max_entry_steps = int(max_entry_steps)
        self.render_mode = None
        if hasattr(self.region, "observation_bounds"):     # a periodic orbit's region (ours)
            low, high = self.region.observation_bounds()
            self._low, self._high = low.astype(np.float32), high.astype(np.float32)
        else:
            center = np.asarray(self.region.center, dtype=float)
            self._low = (np.asarray(self.region.low, dtype=float) - center).astype(np.float32)
            self._high = (np.asarray(self.region.high, dtype=float) - center).astype(np.float32)
        self.observation_space = spaces.Box(self._low, self._high, dtype=np.float32)
        scale = np.float32(config.mu_scale)
        self.action_space = spaces.Box(-scale, scale, shape=(self.system.input_dim,), dtype=np.float32)
        self._x: np.ndarray | None = None
        self._steps = 0
        self._done = True

    # --------------------------------------------------------------------------------------- helpers
    def _observe(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        s, inside = self.region.phi(x[None, :])
        s64 = s[0]
        obs = np.clip(s64.astype(np.float32), self._low, self._high)
        return obs, s64, bool(inside[0])

    def _info(self, inside: bool, **extra) -> dict[str, Any]:
        return {"x": self._x.copy(), "inside": inside, "step": self._steps, **extra}

    # ------------------------------------------------------------------------------------------ API
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:
            seed = check_integer("seed", seed, 0)
        super().reset(seed=seed)
        if options is not None and not isinstance(options, dict):
            raise ValueError(f"options must be a dict (such as {{'x0': [x, y]}}) or None; got {options!r}")
        options = options or {}
        if options.get("x0") is not None:
            x = check_real_vector("options['x0']", options["x0"], self.system.state_dim)
        else:
            config = self.config
            x = random_starts(self.system, [self.np_random], 1, config.init_low, config.init_high,
                              config.start_burn_in)[0, 0]
        entry = 0
        while not self.region.contains(x):
            if entry >= self.max_entry_steps or not np.all(np.isfinite(x)):
                raise RuntimeError(f"the uncontrolled map did not enter D within {entry} steps "
                                   f"(last state {x.tolist()}); is the start in the attractor's basin?")
            x = self.system.step(x[None, :])[0]
            entry += 1
        self._x = x
        self._steps = 0
        self._done = False
        obs, self._s, _ = self._observe(x)
        return obs, self._info(True, uncontrolled_steps=entry)

    def step(self, action: ArrayLike) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._x is None:
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError("the episode has ended (the state left D or K steps passed); call reset()")
        u = check_real_vector("the action", action, self.system.input_dim)
        x_next = self.system.step(self._x[None, :], u[None, :])[0]
        obs, s_next, inside_next = self._observe(x_next)
        reward = float(self.reward_function(self._s[None, :], u[None, :], s_next[None, :],
                                            np.array([inside_next]))[0])
        self._x, self._s = x_next, s_next
        self._steps += 1
        terminated = not inside_next
        truncated = (not terminated) and self._steps >= self.config.steps_per_behaviour
        self._done = terminated or truncated
        return obs, reward, terminated, truncated, self._info(inside_next)

    @property
    def state(self) -> np.ndarray | None:
        """The map's state x (in its own coordinates), None before the first reset."""
        return None if self._x is None else self._x.copy()


    def _default_task(self, config: Config) -> Task:
        raise TypeError(f"{type(self).__name__} needs a task (see chaos_naf.paper.task.make_task)")


class GumowskiMiraEnv(ControlledMapEnv):
    """The controlled Gumowski–Mira map restricted to the region D, as Algorithm 1 sees it.

    ``config`` (default :class:`Config()`, the paper's settings) gives the map, the region
    estimation, the reward, K and the start distribution. ``task`` (from :func:`make_task`) skips
    the region estimation; without it the region is estimated once per config and process.
    """

    def _default_task(self, config: Config) -> Task:
        return task_once(("make_task", config.fingerprint()), lambda: make_task(config))
