"""Ours, not the paper's: closed loops on a perturbed plant, to see how each controller degrades.

Three perturbations of the loop of :func:`~chaos_naf.paper.evaluation.closed_loop`:

* *parameter drift* — the plant's ``b`` and ``eta`` moved by a relative amount while the
  controller keeps what it was built for (:func:`drifted_map`);
* *observation noise* — the controller sees ``x_k + sigma * w_k`` with ``w_k`` standard normal
  from a given :class:`numpy.random.Generator`, while the plant evolves with the true ``x_k``
  (:class:`NoisyObservation`);
* *input saturation* — the plant receives ``clip(u_k, -u_max, u_max)`` (:class:`SaturatedInput`).

The wrappers are controllers themselves (states (N, n) → inputs (N, m)), so they compose with
:class:`~chaos_naf.ours.bank.ControllerBank` and :func:`~chaos_naf.paper.evaluation.closed_loop`;
:func:`perturbed_closed_loop` applies them and runs the loop.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from ..paper.evaluation import SelectableControlLaw, as_input_columns, closed_loop, inputs_of
from ..paper.systems import GumowskiMira
from ..base.validation import check_number, check_positive

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    from ..paper.evaluation import ControlLaw
    from ..paper.systems import ControlledMap

__all__ = ["drifted_map", "NoisyObservation", "SaturatedInput", "perturbed_closed_loop"]


def _relative_change(name: str, value) -> float:
    return check_number(f"{name} (a relative change, 0.05 for +5 %)", value, low=-1, low_open=True)


def _noise_level(name: str, value) -> float:
    return check_number(name, value, low=0)


def drifted_map(system: GumowskiMira, b_change: float = 0.0, eta_change: float = 0.0) -> GumowskiMira:
    """The Gumowski–Mira map with ``b`` and ``eta`` scaled by ``1 + b_change`` and ``1 + eta_change``
    (relative changes: 0.05 is +5 %), the input gain kept. (1, 0) stays a fixed point for every b
    and eta (f1(1) = 1), so a drift moves the dynamics around it, not the target."""
    if not isinstance(system, GumowskiMira):
        raise ValueError(f"drifted_map needs a GumowskiMira map; got {type(system).__name__}")
    b_change = _relative_change("b_change", b_change)
    eta_change = _relative_change("eta_change", eta_change)
    return GumowskiMira(b=system.b * (1.0 + b_change), eta=system.eta * (1.0 + eta_change),
                        input_gain=system.input_gain)


class NoisyObservation:
    """``controller`` fed noisy observations: ``u_k = controller(x_k + sigma * w_k)``, where ``w_k``
    (shape (N, n)) is drawn from ``rng`` at every call, one draw per state and step.

    Its input is not a function of ``x_k`` alone, so it declares itself stateful: ``closed_loop``
    then runs every step exactly (no ``settle_window``) and calls :meth:`reset`, which resets a
    stateful ``controller`` (delayed feedback sees the noisy ``x_{k-1}`` as well as ``x_k``)."""

    stateful = True

    def __init__(self, controller: ControlLaw, sigma: float, rng: np.random.Generator):
        sigma = _noise_level("sigma", sigma)
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy Generator; got {type(rng).__name__}")
        self.controller, self.sigma, self.rng = controller, sigma, rng
        self.state_dim, self.input_dim = int(controller.state_dim), int(controller.input_dim)

    def reset(self, x0: np.ndarray) -> None:
        if self.controller.stateful:
            self.controller.reset(np.asarray(x0, dtype=float))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        observed = x + self.sigma * self.rng.standard_normal(x.shape)
        return inputs_of(self.controller, observed)


class SaturatedInput:
    """``controller`` behind an actuator that saturates: ``u_k = clip(controller(x_k), -u_max, u_max)``.

    Stateless when ``controller`` is (then :meth:`select` passes through, so ``closed_loop`` may
    hold settled starts); stateful controllers are reset through :meth:`reset`."""

    def __init__(self, controller: ControlLaw, u_max: float):
        self.controller, self.u_max = controller, check_positive("u_max", u_max)
        self.state_dim, self.input_dim = int(controller.state_dim), int(controller.input_dim)
        self.stateful = controller.stateful

    def reset(self, x0: np.ndarray) -> None:
        if self.stateful:
            self.controller.reset(x0)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return np.clip(inputs_of(self.controller, np.asarray(x, dtype=float)),
                       -self.u_max, self.u_max)

    def select(self, rows: np.ndarray, n_rows: int) -> Callable[[np.ndarray], np.ndarray]:
        """The saturated inputs of a subset of the rows (see :meth:`ControllerBank.select`)."""
        if not isinstance(self.controller, SelectableControlLaw):
            return self
        inner = self.controller.select(rows, n_rows)
        return lambda x: np.clip(as_input_columns(inner(x), len(x), self.input_dim), -self.u_max, self.u_max)


def perturbed_closed_loop(system: ControlledMap, controller: ControlLaw, starts: ArrayLike, steps: int, *,
                          target: ArrayLike | None, noise_sigma: float = 0.0,
                          rng: np.random.Generator | None = None, u_max: float | None = None,
                          **closed_loop_options: Any) -> dict:
    """:func:`~chaos_naf.paper.evaluation.closed_loop` of ``controller`` on ``system`` (pass a
    :func:`drifted_map` for drift) with observation noise of standard deviation ``noise_sigma``
    (drawn from ``rng``, required when ``noise_sigma > 0``) and inputs saturated at ``u_max``
    (None: no saturation). With ``noise_sigma = 0`` and ``u_max = None`` it is ``closed_loop``
    itself. The returned ``effort`` and ``final_abs_u`` are of the inputs the plant received.
    ``closed_loop_options`` (``tolerance``, ``settle_window``, ``settle_tol``) are passed on; a
    ``settle_window`` is refused with noise, whose inputs never settle."""
    noise_sigma = _noise_level("noise_sigma", noise_sigma)
    if noise_sigma > 0:
        if rng is None:
            raise ValueError("observation noise (noise_sigma > 0) needs rng, a numpy Generator")
        if closed_loop_options.get("settle_window") is not None:
            raise ValueError("settle_window cannot be used with observation noise: the inputs never settle")
        controller = NoisyObservation(controller, noise_sigma, rng)
    if u_max is not None:
        controller = SaturatedInput(controller, u_max)
    return closed_loop(system, controller, starts, steps, target=target, **closed_loop_options)
