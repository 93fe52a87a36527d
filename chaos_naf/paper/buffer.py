"""Experience replay (Algorithm 1, lines 1, 11 and 26), one buffer per learner."""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["Batch", "ReplayBuffers"]


class Batch(NamedTuple):
    """A minibatch for every learner: arrays of shape (E, N, ·)."""

    s: np.ndarray          #: (E, N, n)
    u: np.ndarray          #: (E, N, m)
    r: np.ndarray          #: (E, N)
    s_next: np.ndarray     #: (E, N, n)
    terminal: np.ndarray   #: (E, N), True where s' = s_out


class ReplayBuffers:
    """E ring buffers of ``capacity`` transitions ``(s, u, r, s', terminal)`` each.

    Storage grows by doubling up to ``capacity`` (the paper's 10^6 is rarely filled; allocating it
    for 100 learners at once would take gigabytes), then the oldest transitions are overwritten.
    """

    def __init__(self, n_learners: int, capacity: int, state_dim: int, input_dim: int):
        if int(capacity) < 1:
            raise ValueError(f"the replay capacity must be at least 1; got {capacity!r}")
        self.n_learners, self.capacity = int(n_learners), int(capacity)
        self.state_dim, self.input_dim = state_dim, input_dim
        self.size = np.zeros(self.n_learners, dtype=np.int64)
        self.position = np.zeros(self.n_learners, dtype=np.int64)
        self._allocate(min(self.capacity, 4096))

    def _allocate(self, rows: int) -> None:
        old = getattr(self, "_data", None)
        width = 2 * self.state_dim + self.input_dim + 2
        data = np.zeros((self.n_learners, rows, width), dtype=np.float32)
        if old is not None:
            data[:, :old.shape[1]] = old
        self._data = data

    def add(self, mask: np.ndarray, s, u, r, s_next, terminal) -> None:
        """Store one transition for each learner where ``mask`` is True (arrays indexed by learner)."""
        learners = np.flatnonzero(mask)
        if learners.size == 0:
            return
        needed = int(self.position[learners].max()) + 1
        if needed > self._data.shape[1]:
            self._allocate(min(self.capacity, max(needed, 2 * self._data.shape[1])))
        n, m = self.state_dim, self.input_dim
        row = np.concatenate([s[learners], u[learners], r[learners, None], s_next[learners],
                              terminal[learners, None]], axis=1)
        self._data[learners, self.position[learners]] = row
        self.position[learners] = (self.position[learners] + 1) % self.capacity
        self.size[learners] = np.minimum(self.size[learners] + 1, self.capacity)

    def clear(self, learners: np.ndarray) -> None:
        """Forget every transition of the given learners (their storage is reused from the start)."""
        self.size[learners] = 0
        self.position[learners] = 0

    def sample(self, generators, batch_size: int) -> Batch:
        """``batch_size`` transitions per learner, uniformly with replacement from its own buffer.

        Learners with an empty buffer get index 0 (zeros); the trainer masks them out.
        """
        index = np.stack([g.integers(0, max(int(k), 1), batch_size) for g, k in zip(generators, self.size)])
        rows = self._data[np.arange(self.n_learners)[:, None], index]
        n, m = self.state_dim, self.input_dim
        return Batch(rows[..., :n], rows[..., n:n + m], rows[..., n + m], rows[..., n + m + 1:2 * n + m + 1],
                     rows[..., -1] > 0.5)
