"""Per-learner replay buffers (Algorithm 1, lines 1, 11 and 24)."""
from __future__ import annotations

import numpy as np
import pytest

from chaos_naf.paper.buffer import ReplayBuffers


def transition(E, value, n=2, m=1):
    """Learner-stacked transition whose every field encodes ``value`` (distinct per learner)."""
    base = np.asarray(value, dtype=float).reshape(-1) * np.ones(E) + 1000 * np.arange(E)
    s = np.stack([base, base + 0.25], axis=1)[:, :n]
    u = np.tile(base[:, None] + 0.5, (1, m))
    r = -base
    s_next = s + 0.125
    terminal = (base.astype(int) % 3 == 0)
    return s, u, r, s_next, terminal


def stored_rows(buffers, learner):
    """All stored s[0] values of one learner, via a large sample."""
    g = np.random.default_rng(0)
    gens = [np.random.default_rng(k) for k in range(buffers.n_learners)]
    gens[learner] = g
    batch = buffers.sample(gens, 4000)
    return batch, set(np.round(batch.s[learner, :, 0], 6).tolist())


def test_sample_returns_only_stored_transitions_consistently():
    buffers = ReplayBuffers(2, 100, 2, 1)
    for k in range(10):
        buffers.add(np.array([True, True]), *transition(2, k))
    batch, values = stored_rows(buffers, 0)
    assert values == set(float(k) for k in range(10))
    assert batch.s.shape == (2, 4000, 2) and batch.u.shape == (2, 4000, 1)
    assert batch.r.shape == (2, 4000) and batch.terminal.shape == (2, 4000) and batch.terminal.dtype == bool
    # fields of one sampled row belong to the same transition
    np.testing.assert_allclose(batch.s[..., 1], batch.s[..., 0] + 0.25)
    np.testing.assert_allclose(batch.u[..., 0], batch.s[..., 0] + 0.5)
    np.testing.assert_allclose(batch.r, -batch.s[..., 0])
    np.testing.assert_allclose(batch.s_next, batch.s + 0.125)
    np.testing.assert_array_equal(batch.terminal, np.round(batch.s[..., 0]).astype(int) % 3 == 0)
    # learner 1's rows come from learner 1's buffer only
    assert np.all(batch.s[1, :, 0] >= 1000)


def test_wrap_around_overwrites_oldest():
    buffers = ReplayBuffers(1, 3, 2, 1)
    for k in range(5):
        buffers.add(np.array([True]), *transition(1, k))
        assert buffers.size[0] == min(k + 1, 3)
    assert buffers.position[0] == 5 % 3
    _, values = stored_rows(buffers, 0)
    assert values == {2.0, 3.0, 4.0}
    # the ring: slot 0 holds 3, slot 1 holds 4, slot 2 holds 2
    np.testing.assert_array_equal(buffers.storage[0, :3, 0], [3.0, 4.0, 2.0])


def test_capacity_one():
    buffers = ReplayBuffers(1, 1, 2, 1)
    for k in range(4):
        buffers.add(np.array([True]), *transition(1, k))
    assert buffers.size[0] == 1
    _, values = stored_rows(buffers, 0)
    assert values == {3.0}


def test_growth_by_doubling_keeps_earlier_rows():
    buffers = ReplayBuffers(2, 10000, 2, 1)
    assert buffers.storage.shape[1] == 4096  # starts small
    mask = np.array([True, False])
    for k in range(5000):
        buffers.add(mask, *transition(2, k))
    assert buffers.storage.shape[1] == 8192  # doubled once
    np.testing.assert_array_equal(buffers.storage[0, :5000, 0], np.arange(5000))
    np.testing.assert_array_equal(buffers.size, [5000, 0])
    for k in range(5000, 12000):
        buffers.add(mask, *transition(2, k))
    assert buffers.storage.shape[1] == 10000  # capped at the capacity
    np.testing.assert_array_equal(buffers.size, [10000, 0])
    # rows 0..1999 were overwritten by 10000..11999, the rest kept their order
    np.testing.assert_array_equal(buffers.storage[0, :2000, 0], np.arange(10000, 12000))
    np.testing.assert_array_equal(buffers.storage[0, 2000:, 0], np.arange(2000, 10000))


def test_small_capacity_allocates_only_capacity():
    buffers = ReplayBuffers(3, 10, 2, 1)
    assert buffers.storage.shape[1] == 10


def test_per_learner_masks():
    buffers = ReplayBuffers(3, 50, 2, 1)
    masks = [[True, False, True], [True, False, False], [False, False, True], [True, False, True]]
    for k, mask in enumerate(masks):
        buffers.add(np.array(mask), *transition(3, k))
    np.testing.assert_array_equal(buffers.size, [3, 0, 3])
    np.testing.assert_array_equal(buffers.position, [3, 0, 3])
    # learner 0 stored steps 0, 1, 3 and learner 2 steps 0, 2, 3, each in its own rows
    np.testing.assert_array_equal(buffers.storage[0, :3, 0], [0.0, 1.0, 3.0])
    np.testing.assert_array_equal(buffers.storage[2, :3, 0], [2000.0, 2002.0, 2003.0])
    # an empty learner samples zeros (the trainer masks it out); the others are unaffected by it
    batch = buffers.sample([np.random.default_rng(k) for k in range(3)], 64)
    np.testing.assert_array_equal(batch.s[1], 0.0)
    assert set(batch.s[0, :, 0].tolist()) <= {0.0, 1.0, 3.0}
    assert set(batch.s[2, :, 0].tolist()) <= {2000.0, 2002.0, 2003.0}


def test_all_false_mask_is_a_no_op():
    buffers = ReplayBuffers(2, 5, 2, 1)
    buffers.add(np.array([False, False]), *transition(2, 1))
    np.testing.assert_array_equal(buffers.size, [0, 0])


def test_sampling_of_learner_i_depends_only_on_its_generator_and_buffer():
    a = ReplayBuffers(2, 100, 2, 1)
    b = ReplayBuffers(1, 100, 2, 1)
    for k in range(20):
        s, u, r, sn, t = transition(2, k)
        a.add(np.array([True, k % 2 == 0]), s, u, r, sn, t)
        b.add(np.array([True]), s[:1], u[:1], r[:1], sn[:1], t[:1])
    batch_a = a.sample([np.random.default_rng(5), np.random.default_rng(6)], 64)
    batch_b = b.sample([np.random.default_rng(5)], 64)
    np.testing.assert_array_equal(batch_a.s[0], batch_b.s[0])
    np.testing.assert_array_equal(batch_a.r[0], batch_b.r[0])


def test_multi_dimensional_input_layout():
    buffers = ReplayBuffers(1, 10, 3, 2)
    s = np.array([[1.0, 2.0, 3.0]])
    u = np.array([[4.0, 5.0]])
    buffers.add(np.array([True]), s, u, np.array([-6.0]), np.array([[7.0, 8.0, 9.0]]), np.array([True]))
    batch = buffers.sample([np.random.default_rng(0)], 3)
    np.testing.assert_array_equal(batch.s[0], np.repeat(s, 3, 0))
    np.testing.assert_array_equal(batch.u[0], np.repeat(u, 3, 0))
    np.testing.assert_array_equal(batch.r[0], [-6.0] * 3)
    np.testing.assert_array_equal(batch.s_next[0], [[7.0, 8.0, 9.0]] * 3)
    np.testing.assert_array_equal(batch.terminal[0], [True] * 3)


def test_bad_capacity_rejected():
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffers(1, 0, 2, 1)


class _OneAtATime:
    """The reference: each transition written into its ring the moment it is added."""

    def __init__(self, E, capacity, n, m):
        self.capacity, self.n, self.m = capacity, n, m
        self.data = np.zeros((E, capacity, 2 * n + m + 2), dtype=np.float32)
        self.size = np.zeros(E, dtype=np.int64)
        self.position = np.zeros(E, dtype=np.int64)

    def add(self, mask, s, u, r, s_next, terminal):
        for i in np.flatnonzero(mask):
            self.data[i, self.position[i]] = np.concatenate([s[i], u[i], [r[i]], s_next[i], [terminal[i]]])
            self.position[i] = (self.position[i] + 1) % self.capacity
            self.size[i] = min(self.size[i] + 1, self.capacity)

    def clear(self, learners):
        self.size[learners] = 0
        self.position[learners] = 0


@pytest.mark.parametrize("capacity", [1, 3, 50, 64, 65, 200])
def test_pending_steps_store_what_storing_each_at_once_stores(capacity):
    # add() only keeps a step pending; whatever reads the buffers in between (sizes, samples,
    # clears) finds exactly the rings of writing every transition at once, float32 rounding included
    E, n, m = 4, 2, 1
    rng = np.random.default_rng(capacity)
    fast, reference = ReplayBuffers(E, capacity, n, m), _OneAtATime(E, capacity, n, m)
    for step in range(300):
        mask = rng.random(E) < 0.6
        s, u = rng.normal(size=(E, n)), rng.normal(size=(E, m))
        r, s_next, terminal = rng.normal(size=E), rng.normal(size=(E, n)), rng.random(E) < 0.3
        fast.add(mask, s, u, r, s_next, terminal)
        reference.add(mask, s, u, r, s_next, terminal)
        event = rng.integers(0, 40)
        if event == 0:
            np.testing.assert_array_equal(fast.size, reference.size)
        elif event == 1:
            batch = fast.sample([np.random.default_rng(i) for i in range(E)], 8)
            for i in range(E):
                index = np.random.default_rng(i).integers(0, max(int(reference.size[i]), 1), 8)
                np.testing.assert_array_equal(batch.s[i], reference.data[i, index, :n])
        elif event == 2:
            fast.clear([step % E])
            reference.clear([step % E])
    np.testing.assert_array_equal(fast.position, reference.position)
    np.testing.assert_array_equal(fast.size, reference.size)
    for i in range(E):
        held = int(reference.size[i])
        np.testing.assert_array_equal(fast.storage[i, :held], reference.data[i, :held])
