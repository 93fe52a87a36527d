"""The configuration of Algorithm 1. Defaults are the paper's values (Sec. IV) where it gives them."""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

import numpy as np

from .validation import check_integer, check_number

__all__ = ["AlgorithmConfig"]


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
    """Not in the paper: OU scale sigma (DDPG's 0.2). A prototype learned with 0.2–0.5 and mostly
    failed with 0.05."""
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
    """torch device of the learners' networks: "cpu", or "cuda" when torch sees a GPU."""

    def __post_init__(self):
        problems = self.problems()
        if problems:
            raise ValueError("; ".join(problems))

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
        for name in ("eps", "region_half_width", "m1", "m2", "q", "learning_rate", "mu_scale"):
            check(check_number, name, getattr(self, name), low=0, low_open=True)
        for name in ("beta", "ou_theta"):
            check(check_number, name, getattr(self, name), low=0, high=1, low_open=True)
        check(check_number, "gamma", self.gamma, low=0, high=1, high_open=True)
        check(check_number, "ou_sigma", self.ou_sigma, low=0)
        check(check_number, "b", self.b)
        check(check_number, "eta", self.eta)
        if isinstance(self.p, (bool, np.bool_)) or self.p not in (1, 2, np.inf):
            problems.append(f"p must be 1, 2 or inf; got {self.p!r}")
        if not (isinstance(self.hidden, tuple) and self.hidden and all(
                isinstance(h, (int, np.integer)) and not isinstance(h, (bool, np.bool_)) and h >= 1
                for h in self.hidden)):
            problems.append(f"hidden must be a non-empty tuple of positive layer widths; got {self.hidden!r}")
        try:
            low, high = np.asarray(self.init_low, dtype=float), np.asarray(self.init_high, dtype=float)
            box_ok = (low.shape == high.shape and low.ndim == 1 and low.size >= 1 and np.all(np.isfinite(low))
                      and np.all(np.isfinite(high)) and not np.any(low > high))
        except (TypeError, ValueError):
            box_ok = False
        if not box_ok:
            problems.append(f"init_low and init_high must be finite corners of a box of the same length with "
                            f"init_low <= init_high; got {self.init_low!r} and {self.init_high!r}")
        if self.td_target_clip is not None:
            check(check_number, "td_target_clip", self.td_target_clip)
        if not isinstance(self.device, str) or not self.device.strip():
            problems.append(f"device must be a torch device name such as 'cpu' or 'cuda'; got {self.device!r}")
        elif self.device != "cpu":
            import torch

            try:
                torch.device(self.device)
            except (RuntimeError, TypeError, ValueError):
                problems.append(f"device must be a torch device name such as 'cpu' or 'cuda'; got {self.device!r}")
        return problems

    def replace(self, **changes):
        """A copy with some fields changed (and checked again)."""
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise ValueError(f"unknown Config fields: {', '.join(sorted(unknown))}")
        return dataclasses.replace(self, **changes)

    #: Fields stored as tuples (JSON gives lists).
    TUPLE_FIELDS = ("hidden", "init_low", "init_high")

    def to_dict(self) -> dict:
        data = dataclasses.asdict(self)
        data["p"] = "inf" if self.p == np.inf else self.p
        return data

    @classmethod
    def from_dict(cls, data: dict):
        data = dict(data)
        if data.get("p") == "inf":
            data["p"] = np.inf
        for name in cls.TUPLE_FIELDS:
            if name in data and isinstance(data[name], list):
                data[name] = tuple(data[name])
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in known})

    def fingerprint(self) -> str:
        """A stable text of every field, for cache keys."""
        return json.dumps(self.to_dict(), sort_keys=True)
