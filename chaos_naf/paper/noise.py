"""Exploration noise: the Ornstein–Uhlenbeck process of Eq. (14) and Sec. IV."""
from __future__ import annotations

from typing import Sequence

import numpy as np

__all__ = ["ou_paths"]


def ou_paths(generators: Sequence[np.random.Generator], steps: int, dim: int, theta: float, sigma: float) -> np.ndarray:
    """One OU path per learner, shape (steps, E, dim), started at 0 (Algorithm 1, line 7).

    Discrete form ``delta_{k+1} = delta_k + theta (0 - delta_k) + sigma xi_k``, ``xi_k ~ N(0, 1)``.
    Its stationary standard deviation is ``sigma / sqrt(1 - (1 - theta)^2)``. Each learner draws
    its normals from its own generator, so its path does not depend on the others.
    """
    if not (0.0 < theta <= 1.0):
        raise ValueError(f"the OU rate theta must lie in (0, 1]; got {theta!r}")
    if not (np.isfinite(sigma) and sigma >= 0.0):
        raise ValueError(f"the OU scale sigma must be >= 0; got {sigma!r}")
    xi = np.stack([g.standard_normal((steps, dim)) for g in generators], axis=1)
    # delta_k = (1 - theta) delta_{k-1} + sigma xi_{k-1}, delta_0 = 0. Imported here: scipy.signal
    # takes 1.6 s to import, a third of the package's import, and a reader of stored runs never draws noise
    from scipy.signal import lfilter

    path = lfilter([0.0, sigma], [1.0, -(1.0 - theta)], xi, axis=0)
    return path
