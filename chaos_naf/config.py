"""The configuration of Algorithm 1. Defaults are the paper's values (Sec. IV) where it gives them."""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Config", "METHODS", "METHOD_SETTINGS"]

#: Settings each method changes from the defaults (the paper's method changes nothing).
METHOD_SETTINGS = {
    "paper": {},
    "bias-removal": {"ou_sigma": 0.5, "td_target_clip": 0.0, "behaviours": 20, "restart_checks": (6, 12),
                     "retrain_attempts": 2},
}

#: Training methods selectable with ``train --method``: name → one-line description.
METHODS = {
    "paper": "Algorithm 1 as published: NAF learning inside D, policy applied as learned.",
    "bias-removal": "ours: paper's NAF (sigma=0.5, TD targets clipped to <= 0, restarts of learners that "
                    "do not hold the state), then a model-free closed-loop fixed-point probe and removal of "
                    "the policy's bias u = mu(s) - mu(s*).",
}


@dataclass(frozen=True)
class Config:
    """Every setting of a training run. Each field says where its default comes from."""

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
    """Not in the paper (M): 60 behaviours; the prototype's capture fraction settles within ~40."""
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
    """Not in the paper: clip TD targets to ``<= td_target_clip``. None (the paper) clips nothing;
    0 uses the fact that every reward of Eq. (6) is <= 0, so every true value is <= 0."""
    restart_checks: tuple = ()
    """Not in the paper: after each of these behaviours, a learner whose greedy policy keeps the
    state in D from fewer than half of its ``eval_starts`` starts is restarted from a fresh seed
    (``trainer.RESTART_SEED_STRIDE``); checks at or after the last behaviour are ignored, since a
    restarted learner needs behaviours left. The check needs no truth, only the estimated D. Empty (the
    paper) restarts nothing; ``bias-removal`` checks after behaviours 6 and 12: a learner stuck
    with V ~ -q everywhere (leaving D looks as good as staying) rarely recovers, and a fresh
    learner captures within 6-8 behaviours in about 5 of 6 cases (chapter 5)."""

    # ---- evaluation (not in the paper)
    eval_starts: int = 8
    """Not in the paper: greedy behaviours per learner after each training behaviour, from fresh
    random starts on the attractor; the learning curve averages their rewards (see ``evaluate``)."""
    final_eval_starts: int = 64
    """Not in the paper: random starts of the final greedy evaluation of each learner."""
    eval_grid: int = 41
    """Not in the paper: grid points per axis over D' for the largest V and P."""

    # ---- the improvement of issue 4 (ours; see METHODS)
    method: str = "paper"
    """Training method, one of :data:`METHODS` (``paper``: the published Algorithm 1)."""
    probe_offsets: tuple = (-0.05, 0.05, -0.1, 0.1)
    """``bias-removal`` only: constant input offsets of the closed-loop fixed-point probe."""
    probe_spacings: tuple = (0.01, 0.001)
    """``bias-removal`` only: spacing of the re-probes around the current estimate, one stage each."""
    self_check_runs: int = 5
    """``bias-removal`` only: greedy runs from random starts in the self-check. A learner passes
    when every run ends in D with |u| < 1e-3; it needs no knowledge of the true fixed point."""
    retrain_attempts: int = 0
    """``bias-removal`` only: how often a learner that fails its self-check is trained again from a
    fresh seed (``seed + 1000003 * attempt``); 2 in :data:`METHOD_SETTINGS`."""
    probe_steps: int = 10000
    """``bias-removal`` only: steps each probe is allowed to settle."""

    device: str = "cpu"
    """torch device of the learners' networks: "cpu", or "cuda" when torch sees a GPU."""

    def __post_init__(self):
        problems = []
        positive_ints = ("observe_initial", "observe_steps", "buffer_size", "batch_size",
                         "steps_per_behaviour", "updates_per_round", "update_interval", "behaviours",
                         "eval_starts", "final_eval_starts", "eval_grid", "probe_steps", "self_check_runs")
        for name in positive_ints:
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
                problems.append(f"{name} must be a positive integer; got {value!r}")
        for name in ("eps", "region_half_width", "m1", "m2", "q", "learning_rate", "mu_scale"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                problems.append(f"{name} must be a positive number; got {value!r}")
        if self.p not in (1, 2, np.inf):
            problems.append(f"p must be 1, 2 or inf; got {self.p!r}")
        for name in ("beta", "ou_theta"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0 < value <= 1):
                problems.append(f"{name} must lie in (0, 1]; got {value!r}")
        if not (isinstance(self.gamma, (int, float)) and 0 <= self.gamma < 1):
            problems.append(f"gamma must lie in [0, 1); got {self.gamma!r}")
        if not (isinstance(self.ou_sigma, (int, float)) and np.isfinite(self.ou_sigma) and self.ou_sigma >= 0):
            problems.append(f"ou_sigma must be a number >= 0; got {self.ou_sigma!r}")
        if self.method not in METHODS:
            problems.append(f"method must be one of {', '.join(METHODS)}; got {self.method!r}")
        if not isinstance(self.retrain_attempts, (int, np.integer)) or self.retrain_attempts < 0:
            problems.append(f"retrain_attempts must be an integer >= 0; got {self.retrain_attempts!r}")
        if not (isinstance(self.restart_checks, tuple) and all(
                isinstance(b, (int, np.integer)) and not isinstance(b, bool) and 1 <= b for b in self.restart_checks)):
            problems.append(f"restart_checks must be a tuple of behaviour numbers >= 1; got {self.restart_checks!r}")
        if not isinstance(self.start_burn_in, (int, np.integer)) or isinstance(self.start_burn_in, bool) \
                or self.start_burn_in < 0:
            problems.append(f"start_burn_in must be an integer >= 0; got {self.start_burn_in!r}")
        low, high = np.asarray(self.init_low, dtype=float), np.asarray(self.init_high, dtype=float)
        if low.shape != high.shape or low.ndim != 1 or not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))) \
                or np.any(low > high):
            problems.append(f"init_low and init_high must be finite corners of a box of the same length with "
                            f"init_low <= init_high; got {self.init_low!r} and {self.init_high!r}")
        if self.td_target_clip is not None and not (isinstance(self.td_target_clip, (int, float))
                                                    and np.isfinite(self.td_target_clip)):
            problems.append(f"td_target_clip must be None or a finite number; got {self.td_target_clip!r}")
        if not isinstance(self.learning_starts, int) or self.learning_starts < 1:
            problems.append(f"learning_starts must be a positive integer; got {self.learning_starts!r}")
        if problems:
            raise ValueError("; ".join(problems))

    @classmethod
    def for_method(cls, method: str = "paper", **overrides) -> "Config":
        """The configuration of a method of :data:`METHODS`: its :data:`METHOD_SETTINGS`, then
        ``overrides``. ``bias-removal`` trains its first stage with sigma = 0.5 and TD targets
        clipped to <= 0 for 20 behaviours, settings a prototype found to capture reliably."""
        if method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}; got {method!r}")
        return cls(**{**METHOD_SETTINGS[method], **overrides, "method": method})

    def replace(self, **changes) -> "Config":
        """A copy with some fields changed (and checked again)."""
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise ValueError(f"unknown Config fields: {', '.join(sorted(unknown))}")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        data = dataclasses.asdict(self)
        data["p"] = "inf" if self.p == np.inf else self.p
        return data

    @classmethod
    def from_dict(cls, data: dict) -> "Config":
        data = dict(data)
        if data.get("p") == "inf":
            data["p"] = np.inf
        for name in ("hidden", "init_low", "init_high", "probe_offsets", "probe_spacings", "restart_checks"):
            if name in data and data[name] is not None:
                data[name] = tuple(data[name])
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in known})

    def fingerprint(self) -> str:
        """A stable text of every field, for cache keys."""
        return json.dumps(self.to_dict(), sort_keys=True)
