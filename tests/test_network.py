"""The NAF network of Fig. 3 (Eq. 9-10) for an ensemble of learners."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from chaos_naf.paper.network import NAFEnsemble, tril_size


def gens(*seeds):
    return [np.random.default_rng(s) for s in seeds]


def states(E, B, n, seed=0, scale=1.0):
    return torch.tensor(np.random.default_rng(seed).uniform(-scale, scale, (E, B, n)), dtype=torch.float32)


@pytest.fixture
def net():
    return NAFEnsemble(gens(0, 1, 2), state_dim=2, input_dim=1)


def test_architecture_of_sec_iv(net):
    # three hidden layers of 32, output 1 (V) + m (mu) + m(m+1)/2 (P_L)
    shapes = [tuple(p.shape) for p in net.params]
    assert shapes == [(3, 2, 32), (3, 1, 32), (3, 32, 32), (3, 1, 32), (3, 32, 32), (3, 1, 32), (3, 32, 3), (3, 1, 3)]
    assert net.mu_scale == 2.0 and net.hidden == (32, 32, 32)
    assert [tril_size(m) for m in (1, 2, 3, 4)] == [1, 3, 6, 10]


def test_initial_weights_uniform_in_fan_in_bound(net):
    for p, fan_in in zip(net.params, [2, 2, 32, 32, 32, 32, 32, 32]):
        bound = 1 / np.sqrt(fan_in)
        largest = float(p.detach().abs().max())
        assert 0.5 * bound < largest <= bound + 1e-7


def test_shapes_and_P_symmetric_positive_definite_m1(net):
    out = net(states(3, 50, 2))
    assert out.value.shape == (3, 50) and out.mu.shape == (3, 50, 1) and out.L.shape == (3, 50, 1, 1)
    P = out.P.detach()
    assert torch.all(P > 0)
    # the diagonal of P_L is the exponentiated raw output (Sec. III), so P = exp(raw)^2 for m = 1
    raw = net._last_layer(states(3, 50, 2), net.params)[..., 2].detach()
    np.testing.assert_allclose(out.L[..., 0, 0].detach().numpy(), torch.exp(raw).numpy(), rtol=1e-6)
    np.testing.assert_allclose(P[..., 0, 0].numpy(), torch.exp(2 * raw).numpy(), rtol=1e-5)


@pytest.mark.parametrize("n, m", [(3, 2), (2, 3), (1, 4)])
def test_multi_input_L_lower_triangular_positive_diagonal(n, m):
    network = NAFEnsemble(gens(4, 5), n, m, hidden=(16, 16))
    out = network(states(2, 40, n, scale=3.0))
    assert out.value.shape == (2, 40) and out.mu.shape == (2, 40, m) and out.L.shape == (2, 40, m, m)
    L = out.L.detach().numpy()
    np.testing.assert_array_equal(np.triu(L, k=1), 0.0)
    assert np.all(np.diagonal(L, axis1=-2, axis2=-1) > 0)
    P = out.P.detach().double().numpy()
    np.testing.assert_allclose(P, np.swapaxes(P, -1, -2), atol=1e-6)
    assert np.all(np.linalg.eigvalsh(P) > 0)
    assert float(out.mu.detach().abs().max()) <= 2.0


def test_advantage_non_positive_zero_at_mu_q_equals_v():
    network = NAFEnsemble(gens(7, 8), 3, 2, hidden=(32, 32, 32))
    out = network(states(2, 200, 3, seed=1))
    u = torch.tensor(np.random.default_rng(2).uniform(-4, 4, (2, 200, 2)), dtype=torch.float32)
    A = out.advantage(u)
    assert A.shape == (2, 200) and torch.all(A <= 0)
    assert torch.all(out.advantage(out.mu) == 0)
    np.testing.assert_array_equal(out.q_value(out.mu).detach().numpy(), out.value.detach().numpy())
    # Eq. (9) against an explicit quadratic form
    d = (u - out.mu).double()
    expected = -0.5 * torch.einsum("ebi,ebij,ebj->eb", d, out.P.double(), d)
    np.testing.assert_allclose(A.detach().double().numpy(), expected.detach().numpy(), rtol=1e-4, atol=1e-6)


def test_argmax_of_q_over_fine_grid_is_mu(net):
    s = states(3, 20, 2, seed=3)
    out = net(s)
    grid = torch.linspace(-2.5, 2.5, 5001)  # spacing 0.001
    u = grid.view(1, 1, -1, 1).expand(3, 20, -1, 1)
    # evaluate Q on the grid by repeating the heads along the grid axis
    value, mu, L = out.value.unsqueeze(-1), out.mu.unsqueeze(-2), out.L.unsqueeze(-3)
    z = (L.transpose(-1, -2) @ (u - mu).unsqueeze(-1)).squeeze(-1)
    q = value - 0.5 * (z * z).sum(-1)
    best = grid[q.argmax(dim=-1)]
    np.testing.assert_allclose(best.detach().numpy(), out.mu[..., 0].detach().numpy(), atol=0.001)
    np.testing.assert_allclose(q.max(dim=-1).values.detach().numpy(), out.value.detach().numpy(), atol=1e-4)


def test_mu_bounded_by_mu_scale_for_huge_states():
    network = NAFEnsemble(gens(3), 2, 1, mu_scale=2.0)
    out = network(states(1, 1000, 2, scale=1e4))
    assert float(out.mu.detach().abs().max()) <= 2.0
    network = NAFEnsemble(gens(3), 2, 1, mu_scale=0.5)
    assert float(network(states(1, 1000, 2, scale=1e4)).mu.detach().abs().max()) <= 0.5


@pytest.mark.parametrize("B", [1, 5, 31, 32, 100])
def test_act_agrees_with_forward(net, B):
    """numpy path (B < 32) and torch path (B >= 32) of act() equal forward().mu."""
    s = np.random.default_rng(B).uniform(-1, 1, (3, B, 2))
    mu = net.act(s)
    assert mu.shape == (3, B, 1) and mu.dtype == np.float64
    expected = net(torch.tensor(s, dtype=torch.float32)).mu.detach().numpy()
    np.testing.assert_allclose(mu, expected, rtol=1e-5, atol=1e-6)


def test_act_single_state_per_learner(net):
    s = np.random.default_rng(0).uniform(-1, 1, (3, 2))
    mu = net.act(s)
    assert mu.shape == (3, 1)
    np.testing.assert_allclose(mu, net.act(s[:, None, :])[:, 0], rtol=0, atol=0)


def test_act_follows_weight_updates(net):
    """The numpy views of act() see in-place optimiser steps and loaded weights."""
    s = np.random.default_rng(0).uniform(-1, 1, (3, 4, 2))
    before = net.act(s)
    with torch.no_grad():
        net.params[-1][:, 0, 1] += 0.5  # the mu output bias
    net.weights_changed()
    after = net.act(s)
    assert np.all(after > before)
    np.testing.assert_allclose(after, net(torch.tensor(s, dtype=torch.float32)).mu.detach().numpy(), atol=1e-6)


def test_ensemble_member_equals_single_network():
    ensemble = NAFEnsemble(gens(10, 11, 12, 13), 2, 1)
    for i, seed in enumerate([10, 11, 12, 13]):
        alone = NAFEnsemble(gens(seed), 2, 1)
        for p_ens, p_one in zip(ensemble.learner_params(i), alone.params):
            torch.testing.assert_close(p_ens, p_one.detach(), rtol=0, atol=0)
    # and outputs of learner i depend only on learner i's weights
    s = states(4, 16, 2)
    out_ens = ensemble(s)
    for i, seed in enumerate([10, 11, 12, 13]):
        out_one = NAFEnsemble(gens(seed), 2, 1)(s[i:i + 1])
        torch.testing.assert_close(out_ens.mu[i:i + 1], out_one.mu, rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(out_ens.value[i:i + 1], out_one.value, rtol=1e-6, atol=1e-6)


def test_gradients_of_learner_i_depend_only_on_its_loss():
    network = NAFEnsemble(gens(0, 1), 2, 1)
    out = network(states(2, 8, 2))
    loss = out.q_value(torch.zeros(2, 8, 1))[0].sum()  # learner 0 only
    grads = torch.autograd.grad(loss, network.params)
    for g in grads:
        assert torch.all(g[1] == 0)
        assert torch.any(g[0] != 0)


def test_load_learner_params_round_trip():
    a = NAFEnsemble(gens(1), 2, 1)
    b = NAFEnsemble(gens(2), 2, 1)
    s = np.random.default_rng(0).uniform(-1, 1, (1, 5, 2))
    assert not np.allclose(a.act(s), b.act(s))
    b.act(s)  # build b's numpy views before loading: they must follow the load
    b.load_learner_params(a.learner_params(0))
    for pa, pb in zip(a.params, b.params):
        torch.testing.assert_close(pa.detach(), pb.detach(), rtol=0, atol=0)
    np.testing.assert_array_equal(a.act(s), b.act(s))
    # learner_params is a copy: changing b does not change a
    with torch.no_grad():
        b.params[0].add_(1.0)
    assert not torch.equal(a.params[0], b.params[0])


def test_load_learner_params_shape_mismatch():
    a = NAFEnsemble(gens(1), 2, 1)
    wide = NAFEnsemble(gens(1), 2, 1, hidden=(16, 32, 32))
    with pytest.raises(ValueError, match="does not fit"):
        a.load_learner_params(wide.learner_params(0))
    with pytest.raises(ValueError, match="expected 8 weight tensors"):
        a.load_learner_params(a.learner_params(0)[:-2])
    pair = NAFEnsemble(gens(1, 2), 2, 1)
    with pytest.raises(ValueError, match="does not fit"):
        a.load_learner_params(pair.clone_params())


def test_clone_params_is_detached_copy(net):
    target = net.clone_params()
    for p, t in zip(net.params, target):
        assert not t.requires_grad and torch.equal(p.detach(), t)
        assert t.data_ptr() != p.data_ptr()


def test_evaluate_matches_forward(net):
    s = np.random.default_rng(5).uniform(-1, 1, (3, 7, 2))
    heads = net.evaluate(s)
    out = net(torch.tensor(s, dtype=torch.float32))
    np.testing.assert_allclose(heads["value"], out.value.detach().numpy(), rtol=1e-6)
    np.testing.assert_allclose(heads["mu"], out.mu.detach().numpy(), rtol=1e-6)
    np.testing.assert_allclose(heads["P"], out.P.detach().numpy(), rtol=1e-6)


@pytest.mark.parametrize("kwargs", [dict(state_dim=0, input_dim=1), dict(state_dim=2, input_dim=0),
                                    dict(state_dim=2, input_dim=1, hidden=()),
                                    dict(state_dim=2, input_dim=1, hidden=(32, 0))])
def test_bad_architecture_rejected(kwargs):
    with pytest.raises(ValueError):
        NAFEnsemble(gens(0), **kwargs)


@pytest.mark.parametrize("B", [1, 8, 31, 32, 64])   # numpy's stacked product (B < 32) and torch's (B >= 32)
@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_act_of_some_learners_is_bitwise_their_rows_of_act_of_all(B, precision):
    """act(s, learners=rows) gives each learner the numbers act of all E gives it (the greedy
    evaluation skips idle learners on this), and a weight change reaches the kept subset."""
    E = 12
    network = NAFEnsemble([np.random.default_rng(s) for s in range(E)], 2, 1)
    rng = np.random.default_rng(7)
    s = rng.uniform(-1, 1, (E, B, 2)).astype(np.float32)
    full = network.act(s, precision)
    for _ in range(10):
        rows = np.sort(rng.choice(E, rng.integers(1, E), replace=False))
        np.testing.assert_array_equal(network.act(s[rows], precision, learners=rows), full[rows])
    rows = np.array([1, 4])
    network.act(s[rows], precision, learners=rows)
    with torch.no_grad():
        network.params[0].mul_(0.5)
    network.weights_changed()
    np.testing.assert_array_equal(network.act(s[rows], precision, learners=rows), network.act(s, precision)[rows])
