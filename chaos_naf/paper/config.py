"""The configuration of Algorithm 1. Defaults are the paper's values (Sec. IV) where it gives them."""
from __future__ import annotations

import dataclasses
import functools
import inspect
import json
import numbers
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from ..base.validation import check_integer, check_number, resolve_device

__all__ = ["AlgorithmConfig", "ConfigError", "ENGINES", "MAX_HALF_WIDTH", "MAX_WORK", "check_work", "checked_init", "physical_memory_bytes"]

#: What may compute Algorithm 1 (``AlgorithmConfig.engine``).
ENGINES = ("compiled", "reference")

#: The most elementary steps (a map step with a forward pass, or a minibatch row of an update)
#: one training or evaluation may take: four decades above the paper's protocol of 100 learners.
MAX_WORK = 10 ** 13

#: The largest half-width of D: its corners reach the learner's float32 network.
MAX_HALF_WIDTH = 1e30

_T = TypeVar("_T")
_ConfigT = TypeVar("_ConfigT", bound="AlgorithmConfig")


class ConfigError(ValueError, TypeError):
    """A configuration that cannot be built: one line naming each bad field and what is allowed.

    A ``ValueError`` (a bad value) that is also a ``TypeError``, which Python raises for an unknown
    keyword argument, so either ``except`` catches it."""


def checked_init(cls: type[_T]) -> type[_T]:
    """Wrap the ``__init__`` a dataclass generated so that unknown or surplus arguments raise a
    :class:`ConfigError` of one line instead of Python's ``TypeError`` (apply above ``@dataclass``)."""
    generated = cls.__init__
    signature = inspect.signature(generated)
    names = [name for name in signature.parameters if name != "self"]

    @functools.wraps(generated)
    def __init__(self, *args, **kwargs):
        unknown = sorted(set(kwargs) - set(names))
        if unknown:
            raise ConfigError(f"unknown Config fields: {', '.join(unknown)}")
        if len(args) > len(names):
            raise ConfigError(f"Config takes at most {len(names)} positional values; got {len(args)}")
        doubled = sorted(set(names[:len(args)]) & set(kwargs))
        if doubled:
            raise ConfigError(f"Config fields given twice (by position and by name): {', '.join(doubled)}")
        generated(self, *args, **kwargs)

    cls.__init__ = __init__
    return cls


def _plain(value):
    """numpy scalars and other real numbers (``Fraction``) as the Python numbers they hold, numpy
    strings as ``str``; booleans stay, to be refused."""
    if isinstance(value, (bool, np.bool_)):
        return value
    if isinstance(value, (np.integer, numbers.Integral)) and type(value) is not int:
        return int(value)
    if isinstance(value, (np.floating, numbers.Real)) and type(value) not in (int, float):
        return float(value)
    if isinstance(value, np.str_):
        return str(value)
    return value


def check_work(parts: dict, what: str) -> None:
    """A :class:`ConfigError` of one line when the steps of ``parts`` (name -> count) add up to more
    than :data:`MAX_WORK`; ``what`` names the work (``"--learners 4: training"``)."""
    total = sum(int(v) for v in parts.values())
    if total > MAX_WORK:
        largest = max(parts, key=parts.get)
        raise ConfigError(f"{what} takes about {total:.3g} steps ({largest} {parts[largest]:.3g}), more than the "
                          f"{MAX_WORK:.0e} allowed (at 1e8 steps a second, more than {MAX_WORK / 1e8 / 3600:.0f} "
                          f"hours); make the settings smaller")


def physical_memory_bytes() -> int | None:
    """This machine's physical memory in bytes (None where the platform does not say)."""
    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, OSError, ValueError):
        return None


@checked_init
@dataclass(frozen=True)
class AlgorithmConfig:
    """Every setting of Algorithm 1 and of its greedy evaluation. Each field says where its default
    comes from: the paper's table (Sec. IV) where it gives one, else our choice and why.

    The configuration users build, :class:`chaos_naf.Config`, extends this with the training method
    and the settings of our additions (:mod:`chaos_naf.ours.methods`); Algorithm 1 reads only these."""

    # ---- the system (Sec. IV, Eq. 15–17)
    b: float = 0.008
    """Gumowski–Mira parameter b (Sec. IV)."""
    eta: float = -0.8
    """Gumowski–Mira parameter eta (Sec. IV)."""

    # ---- region estimation (Sec. II, Eq. 2–5)
    eps: float = 0.02
    """Threshold epsilon of Eq. (2) (Sec. IV)."""
    p: float = 1
    """Norm of Eq. (2): 1, 2 or inf (Sec. IV: l_1)."""
    observe_initial: int = 20000
    """Not in the paper: uncontrolled behaviours observed. With ``observe_steps`` this gives
    8·10^7 updates and several hundred kept states, enough for the estimate to settle to ~0.005."""
    observe_steps: int = 4000
    """Not in the paper: steps per uncontrolled behaviour (see ``observe_initial``)."""
    region_half_width: float = 1.0
    """Half-width of the box D in the infinity norm (Fig. 1 and Eq. 18: ``||x - x_hat_f||_inf <= 1``)."""
    region_seed: int = 0
    """Not in the paper: seed of the uncontrolled observations. The region is estimated once and
    shared by all learners (the paper's Algorithm 1 line 4 re-estimates per run; the estimate is the
    same data-driven step either way, and sharing it keeps learners comparable)."""

    # ---- the reward (Eq. 6, Eq. 19–21)
    m1: float = 0.08
    """M1 = m1 · I (Eq. 19)."""
    m2: float = 0.18
    """M2 (Eq. 20)."""
    q: float = 20.0
    """Exit penalty q (Eq. 21)."""

    # ---- the network (Fig. 3, Sec. IV)
    hidden: tuple = (32, 32, 32)
    """Three hidden ReLU layers of 32 units (Sec. IV)."""
    mu_scale: float = 2.0
    """mu(s) = 2 tanh(·) (Sec. IV: "2 times weighted hyperbolic tangent")."""

    # ---- learning (Sec. IV, Algorithm 1)
    buffer_size: int = 1_000_000
    """Replay buffer size (Sec. IV: 1.0·10^6)."""
    batch_size: int = 64
    """Minibatch size N (Sec. IV)."""
    learning_rate: float = 1.25e-3
    """Adam step size (Sec. IV)."""
    beta: float = 0.01
    """Soft target update rate, Eq. (13) (Sec. IV), applied after every gradient step."""
    gamma: float = 0.99
    """Discount rate (Sec. IV)."""
    steps_per_behaviour: int = 10800
    """K, state transitions per behaviour (Sec. IV). We run k = 0..K-1, i.e. K transitions."""
    updates_per_round: int = 2
    """I, gradient steps every ``update_interval`` steps (Sec. IV)."""
    update_interval: int = 80
    """k_p (Sec. IV)."""
    behaviours: int = 60
    """Not in the paper (M): 60 behaviours; the capture fraction of 100 learners settles within ~40."""
    learning_starts: int = 64
    """Not in the paper: a learner starts its updates once its buffer holds this many transitions
    (one minibatch), so that a minibatch never repeats a handful of transitions."""
    ou_theta: float = 0.15
    """Not in the paper (it says only "an Ornstein–Uhlenbeck process"): rate theta of the discrete
    OU process, the value of the DDPG paper."""
    ou_sigma: float = 0.2
    """Not in the paper: OU scale sigma (DDPG's 0.2; the ``bias-removal`` method uses 0.5, and
    chapter 4's exercise runs the trained policies under other scales)."""
    init_low: tuple = (-3.0, -3.0)
    """Not in the paper: each behaviour starts uniformly in the box [init_low, init_high], which
    lies in the attractor's basin, then runs ``start_burn_in`` uncontrolled steps onto the attractor."""
    init_high: tuple = (3.0, 3.0)
    """See ``init_low``."""
    start_burn_in: int = 100
    """Not in the paper: uncontrolled steps before a behaviour starts (see ``init_low``)."""
    td_target_clip: float | None = None
    """Not in the paper (an option of line 12 that our ``bias-removal`` method sets): clip TD targets
    to ``<= td_target_clip``. None (the paper) clips nothing; 0 uses the fact that every reward of
    Eq. (6) is <= 0, so every true value is <= 0."""
    # ---- evaluation (not in the paper)
    eval_starts: int = 8
    """Not in the paper: greedy behaviours per learner after each training behaviour, from fresh
    random starts on the attractor; the learning curve averages their rewards (see ``evaluate``)."""
    final_eval_starts: int = 64
    """Not in the paper: random starts of the final greedy evaluation of each learner."""
    eval_grid: int = 41
    """Not in the paper: grid points per axis over D' for the largest V and P."""

    device: str = "cpu"
    """torch device of the learners' networks: "cpu", or "cuda" (``cuda:i``) when torch sees that
    GPU on this machine (checked by :func:`~chaos_naf.base.validation.resolve_device`)."""
    engine: str = "compiled"
    """Not in the paper: what computes Algorithm 1. "compiled" (:mod:`chaos_naf.paper.compiled`: a
    whole behaviour and the greedy evaluation in numba, the learners on every core) for the maps
    the package ships, on the CPU; "reference" (:mod:`chaos_naf.paper.algorithm`: the readable
    torch implementation the compiled one is checked against). The same algorithm with other
    rounding, so other trajectories of the chaotic map: equivalent in distribution, not bitwise
    (``benchmarks/equivalence.py``). A plant or device the compiled engine cannot run trains on the
    reference engine, and the run says so in one line."""

    def __post_init__(self):
        self._normalise()
        problems = self.problems()
        if problems:
            raise ConfigError("; ".join(problems))

    def _normalise(self) -> None:
        """numpy scalars become Python numbers (also inside the tuple fields), integers given for a
        float field become floats and ``p`` becomes 1, 2 or inf: equal
        configurations have equal fields, so :meth:`fingerprint` and ``==`` agree with the values."""
        for f in dataclasses.fields(self):
            value = _plain(getattr(self, f.name))
            default = f.default if f.default is not dataclasses.MISSING else (
                f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
            if isinstance(value, tuple):
                value = tuple(_plain(v) for v in value)
                if isinstance(default, tuple) and default and all(type(d) is float for d in default):
                    value = tuple(float(v) if type(v) is int else v for v in value)
            elif type(value) is int and (type(default) is float or str(f.type).startswith("float")):
                value = float(value)
            if f.name == "p" and type(value) in (int, float) and value in (1, 2, np.inf):
                value = np.inf if value == np.inf else int(value)
            object.__setattr__(self, f.name, value)

    def problems(self) -> list[str]:
        """What is wrong with the fields, one line each (empty when the configuration is valid)."""
        problems = []

        def check(function, *args, **kwargs):
            try:
                function(*args, **kwargs)
            except ValueError as error:
                problems.append(str(error))

        for name in ("observe_initial", "observe_steps", "buffer_size", "batch_size", "steps_per_behaviour",
                     "updates_per_round", "update_interval", "behaviours", "eval_starts", "final_eval_starts",
                     "eval_grid", "learning_starts"):
            check(check_integer, name, getattr(self, name), 1)
        check(check_integer, "start_burn_in", self.start_burn_in, 0)
        check(check_integer, "region_seed", self.region_seed, 0)
        for name in ("eps", "m1", "m2", "q", "learning_rate", "mu_scale"):
            check(check_number, name, getattr(self, name), low=0, low_open=True)
        check(check_number, "region_half_width", self.region_half_width, low=0, high=MAX_HALF_WIDTH, low_open=True)
        for name in ("beta", "ou_theta"):
            check(check_number, name, getattr(self, name), low=0, high=1, low_open=True)
        check(check_number, "gamma", self.gamma, low=0, high=1, high_open=True)
        check(check_number, "ou_sigma", self.ou_sigma, low=0)
        check(check_number, "b", self.b)
        check(check_number, "eta", self.eta)
        if type(self.p) not in (int, float) or self.p not in (1, 2, np.inf):
            problems.append(f"p must be 1, 2 or inf; got {self.p!r}")
        if not (isinstance(self.hidden, tuple) and self.hidden and all(
                isinstance(h, (int, np.integer)) and not isinstance(h, (bool, np.bool_)) and h >= 1
                for h in self.hidden)):
            problems.append(f"hidden must be a non-empty tuple of positive layer widths; got {self.hidden!r}")
        box_ok = all(isinstance(corner, tuple) and corner and all(
            type(v) in (int, float) for v in corner) for corner in (self.init_low, self.init_high))
        if box_ok:
            low, high = np.asarray(self.init_low, dtype=float), np.asarray(self.init_high, dtype=float)
            with np.errstate(over="ignore"):
                box_ok = (low.shape == high.shape and np.all(np.isfinite(low)) and np.all(np.isfinite(high))
                          and not np.any(low > high) and np.all(np.isfinite(high - low)))
        if not box_ok:
            problems.append(f"init_low and init_high must be finite corners of a box of the same length with "
                            f"init_low <= init_high and a finite width init_high - init_low; got "
                            f"{self.init_low!r} and {self.init_high!r}")
        if self.td_target_clip is not None:
            check(check_number, "td_target_clip", self.td_target_clip)
        if not isinstance(self.engine, str) or self.engine not in ENGINES:
            problems.append(f"engine must be one of {', '.join(ENGINES)}; got {self.engine!r}")
        if not isinstance(self.device, str):      # a name, so that the configuration stays JSON
            problems.append(f"device must be a torch device name such as 'cpu' or 'cuda'; got {self.device!r}")
        elif self.device != "cpu":                # "cpu" needs no torch to be checked
            check(resolve_device, self.device)
        return problems

    def memory_estimate(self, n_learners: int, state_dim: int = 2, input_dim: int = 1) -> dict:
        """Bytes the largest arrays of a training run of ``n_learners`` learners on a system of
        these dimensions may hold at once, by part (an upper estimate; see :meth:`check_memory`)."""
        E, n, m = n_learners, state_dim, input_dim
        K, M = self.steps_per_behaviour, self.behaviours
        widths = [n, *self.hidden, 1 + m + m * (m + 1) // 2]
        params = sum(a * b + b for a, b in zip(widths[:-1], widths[1:]))
        activations = sum(widths[1:])
        starts = max(self.eval_starts, self.final_eval_starts)
        grid = self.eval_grid ** n
        # The replay storage doubles from 4096 rows up to the capacity (or what a run can store);
        # while it grows, the old and the new storage coexist.
        rows = min(self.buffer_size, max(4096, 2 * M * K))
        return {
            "networks": E * params * 4 * 8,                       # weights, target, Adam moments, grads, copies
            "replay buffers": E * rows * (2 * n + m + 2) * 4 * 3 // 2,
            "minibatches": E * self.batch_size * (8 + (2 * n + m + 2) * 4 * 3 + activations * 4 * 6),
            "exploration noise": E * K * m * 8 * 3,
            "history": E * M * 16 * 8,
            "greedy evaluation": E * starts * (n * 8 * 8 + activations * 4 * 2),
            "value extremes": E * grid * (activations + m * m) * 4 * 2 + grid * n * 8,
            "region estimation": self.observe_initial * n * 8 * 2,
        }

    def work_estimate(self, n_learners: int, state_dim: int = 2) -> dict:
        """Elementary steps of a training run of ``n_learners`` learners, by part: a step of the
        map with one forward pass of a network, or one minibatch row of an update. A lower bound of
        the time it takes (see :data:`MAX_WORK`)."""
        E, K, M = n_learners, self.steps_per_behaviour, self.behaviours
        episode = self.start_burn_in + K
        return {
            "behaviours": E * M * episode,
            "updates": E * M * -(-K // self.update_interval) * self.updates_per_round * self.batch_size,
            "greedy evaluation": E * (M * self.eval_starts + self.final_eval_starts) * episode,
            "value extremes": E * (M + 1) * self.eval_grid ** state_dim,
            "region estimation": self.observe_initial * self.observe_steps,
        }

    def check_fits(self, n_learners: int, state_dim: int = 2, input_dim: int = 1, *,
                   available: int | None = None, name: str = "n_learners") -> None:
        """A :class:`ConfigError` when a run of ``n_learners`` learners would need more memory than
        this machine has (``available`` bytes; default: its physical memory), or more than
        :data:`MAX_WORK` steps (:meth:`work_estimate`), before anything is allocated. ``name`` is
        how the message names the learner count (``--learners`` on the command line)."""
        n_learners = check_integer(name, n_learners, 1)
        available = physical_memory_bytes() if available is None else available
        parts = self.memory_estimate(n_learners, state_dim, input_dim)
        total = sum(parts.values())
        if available is None or total <= available:
            check_work(self.work_estimate(n_learners, state_dim), f"{name} {n_learners}: training")
            return
        fixed = self.memory_estimate(1, state_dim, input_dim)["region estimation"]
        per_learner = max((total - parts["region estimation"]) / n_learners, 1)
        most = int(max(available - fixed, 0) // per_learner)
        largest = max(parts, key=parts.get)
        advice = (f"use at most {most} learner(s) with these settings, or smaller settings" if most >= 1
                  else "these settings do not fit even one learner; make them smaller")
        raise ConfigError(f"{name} {n_learners}: training needs about {total / 2 ** 30:.3g} GiB of memory "
                          f"({largest} {parts[largest] / 2 ** 30:.3g} GiB), more than the {available / 2 ** 30:.3g} "
                          f"GiB this machine has; {advice}")

    def replace(self: _ConfigT, **changes: Any) -> _ConfigT:
        """A copy with some fields changed (and checked again)."""
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise ConfigError(f"unknown Config fields: {', '.join(sorted(unknown))}")
        return dataclasses.replace(self, **changes)

    #: Fields stored as tuples (JSON gives lists).
    TUPLE_FIELDS = ("hidden", "init_low", "init_high")

    def to_dict(self) -> dict:
        data = dataclasses.asdict(self)
        data["p"] = "inf" if self.p == np.inf else self.p
        return data

    @classmethod
    def from_dict(cls: type[_ConfigT], data: Mapping) -> _ConfigT:
        """The configuration :meth:`to_dict` wrote (also after a JSON round trip). A key that is no
        field raises a :class:`ConfigError` naming it, as :meth:`replace` does; the fields of a
        subclass (``Config``'s method settings, read into an ``AlgorithmConfig``) are skipped."""
        if not isinstance(data, Mapping):
            raise ConfigError(f"a Config is read from a dict of its fields; got {type(data).__name__}")
        data = dict(data)
        if data and "engine" not in data:     # written before the compiled engine: the reference's run
            data["engine"] = "reference"
        if data.get("p") == "inf":
            data["p"] = np.inf
        for name in cls.TUPLE_FIELDS:
            if name in data and isinstance(data[name], list):
                data[name] = tuple(data[name])
        known = {f.name for f in dataclasses.fields(cls)}
        of_subclasses = {f.name for sub in _subclasses(cls) for f in dataclasses.fields(sub)}
        unknown = sorted(str(k) for k in data if k not in known and k not in of_subclasses)
        if unknown:
            raise ConfigError(f"unknown Config fields: {', '.join(unknown)}")
        return cls(**{k: v for k, v in data.items() if k in known})

    def fingerprint(self) -> str:
        """A stable text of every field, for cache keys."""
        return json.dumps(self.to_dict(), sort_keys=True)


def _subclasses(cls) -> list:
    found = []
    for sub in cls.__subclasses__():
        if dataclasses.is_dataclass(sub):
            found.append(sub)
        found += _subclasses(sub)
    return found
