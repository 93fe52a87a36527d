"""Experience replay (Algorithm 1, lines 1, 11 and 26), one buffer per learner."""
from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

__all__ = ["Batch", "ReplayBuffers"]

#: Transitions held back before they are written into the rings together (at most; fewer when the
#: capacity is smaller, so that no learner writes one slot twice in one flush).
PENDING_STEPS = 64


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

    :meth:`add` is called at every step of a behaviour for every learner; it only copies the step's
    arrays into a block of pending steps, and the transitions of that block are written into the
    rings together (:meth:`flush`) before anything reads them: :meth:`sample`, :meth:`clear`,
    ``size``, ``position`` and ``storage``. What is stored, and where, is what storing each
    transition at once would give (float32, in the order added).
    """

    def __init__(self, n_learners: int, capacity: int, state_dim: int, input_dim: int):
        if int(capacity) < 1:
            raise ValueError(f"the replay capacity must be at least 1; got {capacity!r}")
        self.n_learners, self.capacity = int(n_learners), int(capacity)
        self.state_dim, self.input_dim = state_dim, input_dim
        self._size = np.zeros(self.n_learners, dtype=np.int64)
        self._position = np.zeros(self.n_learners, dtype=np.int64)
        self._width = 2 * state_dim + input_dim + 2
        self._data = np.zeros((self.n_learners, 0, self._width), dtype=np.float32)
        self._allocate(min(self.capacity, 4096))
        steps = min(PENDING_STEPS, self.capacity)
        self._pending = np.zeros((steps, self.n_learners, self._width), dtype=np.float32)
        self._pending_mask = np.zeros((steps, self.n_learners), dtype=bool)
        self._pending_steps = 0

    @property
    def size(self) -> np.ndarray:
        """Transitions held per learner, (E,) (at most ``capacity``)."""
        self.flush()
        return self._size

    @property
    def position(self) -> np.ndarray:
        """The slot each learner's next transition goes to, (E,)."""
        self.flush()
        return self._position

    @property
    def storage(self) -> np.ndarray:
        """The rings themselves, (E, allocated slots, 2n + m + 2) float32: per slot s, u, r, s', terminal."""
        self.flush()
        return self._data

    def _allocate(self, rows: int) -> None:
        old = self._data
        data = np.zeros((self.n_learners, rows, self._width), dtype=np.float32)
        data[:, :old.shape[1]] = old
        self._data = data

    def add(self, mask: np.ndarray, s: np.ndarray, u: np.ndarray, r: np.ndarray, s_next: np.ndarray,
            terminal: np.ndarray) -> None:
        """Store one transition for each learner where ``mask`` is True (arrays indexed by learner)."""
        mask = np.asarray(mask, dtype=bool)
        if not mask.any():
            return
        n, m = self.state_dim, self.input_dim
        row = self._pending[self._pending_steps]
        row[:, :n] = s
        row[:, n:n + m] = u
        row[:, n + m] = r
        row[:, n + m + 1:2 * n + m + 1] = s_next
        row[:, -1] = terminal
        self._pending_mask[self._pending_steps] = mask
        self._pending_steps += 1
        if self._pending_steps == len(self._pending):
            self.flush()

    def flush(self) -> None:
        """Write the pending transitions into the rings (each learner's in the order added)."""
        steps = self._pending_steps
        if steps == 0:
            return
        self._pending_steps = 0
        mask = self._pending_mask[:steps]
        step, learner = np.nonzero(mask)                       # ordered by step: the order added
        order = (np.cumsum(mask, axis=0) - 1)[step, learner]   # the how-manieth of its learner's
        added = mask.sum(axis=0)
        needed = int(min(self.capacity, (self._position + added).max()))
        if needed > self._data.shape[1]:
            self._allocate(min(self.capacity, max(needed, 2 * self._data.shape[1])))
        slot = (self._position[learner] + order) % self.capacity
        self._data[learner, slot] = self._pending[step, learner]
        self._position = (self._position + added) % self.capacity
        self._size = np.minimum(self._size + added, self.capacity)

    def clear(self, learners: np.ndarray) -> None:
        """Forget every transition of the given learners (their storage is reused from the start)."""
        self.flush()
        self._size[learners] = 0
        self._position[learners] = 0

    def sample(self, generators: Sequence[np.random.Generator], batch_size: int) -> Batch:
        """``batch_size`` transitions per learner, uniformly with replacement from its own buffer.

        Learners with an empty buffer get index 0 (zeros); the trainer masks them out.
        """
        self.flush()
        index = np.stack([g.integers(0, max(int(k), 1), batch_size) for g, k in zip(generators, self._size)])
        rows = self._data[np.arange(self.n_learners)[:, None], index]
        n, m = self.state_dim, self.input_dim
        return Batch(rows[..., :n], rows[..., n:n + m], rows[..., n + m], rows[..., n + m + 1:2 * n + m + 1],
                     rows[..., -1] > 0.5)
