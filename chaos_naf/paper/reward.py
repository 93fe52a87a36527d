"""The reward of Eq. (6)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

__all__ = ["QuadraticReward"]


@dataclass(frozen=True)
class QuadraticReward:
    """Eq. (6): ``R(s, u, s') = -(s' - s)^T M1 (s' - s) - u^T M2 u`` if ``s' != s_out``, else ``-q``.

    The reward is largest (0) for a state that does not move under a zero input: it rewards
    *stationarity*, not closeness to x_hat_f, so the learner must find the fixed point itself.
    """

    M1: np.ndarray
    M2: np.ndarray
    q: float

    def __post_init__(self):
        M1 = np.atleast_2d(np.asarray(self.M1, dtype=float))
        M2 = np.atleast_2d(np.asarray(self.M2, dtype=float))
        for name, M in (("M1", M1), ("M2", M2)):
            if M.shape[0] != M.shape[1] or not np.allclose(M, M.T) or np.any(np.linalg.eigvalsh(M) <= 0):
                raise ValueError(f"{name} must be a symmetric positive definite matrix; got {M.tolist()}")
        if not (np.isfinite(self.q) and self.q > 0):
            raise ValueError(f"q must be a positive number (a large penalty); got {self.q!r}")
        object.__setattr__(self, "M1", M1)
        object.__setattr__(self, "M2", M2)

    def __call__(self, s: ArrayLike, u: ArrayLike, s_next: ArrayLike, next_inside: ArrayLike) -> np.ndarray:
        """Rewards for batches: ``s``, ``s_next`` (N, n), ``u`` (N, m), ``next_inside`` (N,) bool."""
        ds = np.asarray(s_next, dtype=float) - np.asarray(s, dtype=float)
        u = np.asarray(u, dtype=float)
        quadratic = -np.add.reduce((ds @ self.M1) * ds, axis=-1) - np.add.reduce((u @ self.M2) * u, axis=-1)
        return np.where(next_inside, quadratic, -self.q)
