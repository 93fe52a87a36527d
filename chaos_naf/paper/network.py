"""The NAF network of Fig. 3 for an ensemble of E independent learners (Eq. 9–10).

Every learner has its own weights; they are stored stacked, ``W[l]`` of shape (E, in, out), so that
one batched matrix product (``torch.baddbmm``) evaluates all E networks at once. Learner i's
outputs and gradients depend only on learner i's weights and data: E = 1 is the ordinary network.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple, Sequence

import numpy as np
import torch

from ..base.validation import resolve_device

if TYPE_CHECKING:
    from numpy.typing import DTypeLike

__all__ = ["NAFOutput", "NAFEnsemble", "tril_size", "numpy_policy"]


def tril_size(m: int) -> int:
    """Number of entries of an m × m lower-triangular matrix."""
    return m * (m + 1) // 2


def numpy_policy(layers: Sequence[tuple[np.ndarray, np.ndarray]], s: np.ndarray, mu_scale: float, input_dim: int,
                 tanh_dtype: DTypeLike = np.float32) -> np.ndarray:
    """The policy head ``mu(s) = mu_scale · tanh(·)`` of Fig. 3 in numpy: the one numpy forward pass
    of the package (the learners' :meth:`NAFEnsemble.act`, a trained controller and a bank of them).

    ``layers`` are pairs ``(W, b)`` that broadcast with ``s`` in ``np.matmul(h, W) + b`` (stacked
    per learner (E, in, out) and (E, 1, out), or one learner's (in, out) and (out,)); ``s`` is
    float32. ReLU follows every layer but the last. ``tanh_dtype`` is the precision of the tanh:
    float32 in training (the network's own precision), float64 in a controller file's policy.
    Returns float64 inputs of shape (..., input_dim).
    """
    h = s
    last = len(layers) - 1
    for layer, (W, b) in enumerate(layers):
        h = np.matmul(h, W) + b
        if layer < last:
            np.maximum(h, 0.0, out=h)
    return (mu_scale * np.tanh(h[..., 1:1 + input_dim].astype(tanh_dtype))).astype(np.float64)


class NAFOutput(NamedTuple):
    """Heads of Fig. 3 for states of shape (E, B, n)."""

    value: torch.Tensor   #: V(s), shape (E, B)
    mu: torch.Tensor      #: mu(s) = mu_scale · tanh(·), shape (E, B, m)
    L: torch.Tensor       #: P_L(s), lower triangular with exponentiated diagonal, shape (E, B, m, m)

    @property
    def P(self) -> torch.Tensor:
        """``P = P_L P_L^T``, symmetric positive definite (Eq. 9), shape (E, B, m, m)."""
        return self.L @ self.L.transpose(-1, -2)

    def advantage(self, u: torch.Tensor) -> torch.Tensor:
        """``A(s, u) = -1/2 (u - mu)^T P_L P_L^T (u - mu)`` (Eq. 9), shape (E, B); A <= 0, A(s, mu) = 0."""
        if self.L.shape[-1] == 1:   # m = 1: the 1 x 1 product is one multiplication, the same number
            z = self.L[..., 0] * (u - self.mu)
        else:
            z = (self.L.transpose(-1, -2) @ (u - self.mu).unsqueeze(-1)).squeeze(-1)
        return -0.5 * (z * z).sum(-1)

    def q_value(self, u: torch.Tensor) -> torch.Tensor:
        """``Q(s, u) = V(s) + A(s, u)`` (Eq. 10), shape (E, B); max over u is V(s), at u = mu(s)."""
        return self.value + self.advantage(u)


class NAFEnsemble:
    """E NAF networks: a shared trunk of ReLU layers, then three linear heads (Fig. 3, Sec. IV).

    Trunk ``h = ReLU(W3 ReLU(W2 ReLU(W1 s + b1) + b2) + b3)`` (3 × 32 units in the paper);
    heads ``V(s) = w_V h``, ``mu(s) = mu_scale · tanh(w_mu h)`` (``mu_scale = 2``), and the
    m(m+1)/2 entries of ``P_L(s) = w_L h`` with the diagonal exponentiated.
    Weights start as in ``torch.nn.Linear`` (uniform in ±1/sqrt(fan_in)), drawn per learner
    from that learner's own generator, so learner i's start does not depend on E.
    """

    def __init__(self, generators: Sequence[np.random.Generator], state_dim: int, input_dim: int,
                 hidden: Sequence[int] = (32, 32, 32), mu_scale: float = 2.0,
                 device: str | torch.device = "cpu"):
        if state_dim < 1 or input_dim < 1:
            raise ValueError(f"state and input dimensions must be >= 1; got {state_dim}, {input_dim}")
        if not hidden or any(int(h) < 1 for h in hidden):
            raise ValueError(f"hidden must list positive layer widths; got {tuple(hidden)!r}")
        self.n_learners = len(generators)
        self.state_dim, self.input_dim = int(state_dim), int(input_dim)
        self.hidden = tuple(int(h) for h in hidden)
        self.mu_scale = float(mu_scale)
        self.device = resolve_device(device)
        widths = [self.state_dim, *self.hidden, 1 + self.input_dim + tril_size(self.input_dim)]
        self.params: list[torch.Tensor] = []
        for fan_in, fan_out in zip(widths[:-1], widths[1:]):
            bound = 1.0 / math.sqrt(fan_in)
            weight = np.stack([g.uniform(-bound, bound, (fan_in, fan_out)) for g in generators])
            bias = np.stack([g.uniform(-bound, bound, (1, fan_out)) for g in generators])
            self.params += [torch.tensor(weight, dtype=torch.float32, device=self.device),
                            torch.tensor(bias, dtype=torch.float32, device=self.device)]
        for p in self.params:
            p.requires_grad_(True)
        rows, cols = torch.tril_indices(self.input_dim, self.input_dim)
        self._tril_rows, self._tril_cols = rows.to(self.device), cols.to(self.device)
        self._numpy_views: list[np.ndarray] | None = None
        self._float64_copies: list[np.ndarray] | None = None
        self._subset_key: tuple | None = None     # the learners of the last subset act() used
        self._subset: list = []

    # ----------------------------------------------------------------------------------------- torch
    def _last_layer(self, s: torch.Tensor, params: Sequence[torch.Tensor]) -> torch.Tensor:
        """The trunk and the linear output layer, before the heads' nonlinearities: (E, B, out)."""
        h = s
        n_layers = len(params) // 2
        for layer in range(n_layers):
            h = torch.baddbmm(params[2 * layer + 1], h, params[2 * layer])
            if layer < n_layers - 1:
                h = torch.relu(h)
        return h

    def forward(self, s: torch.Tensor, params: Sequence[torch.Tensor] | None = None) -> NAFOutput:
        """All heads for states ``s`` of shape (E, B, n); ``params`` defaults to this network's."""
        h = self._last_layer(s, self.params if params is None else params)
        m = self.input_dim
        value = h[..., 0]
        mu = self.mu_scale * torch.tanh(h[..., 1:1 + m])
        entries = h[..., 1 + m:]
        if m == 1:   # P_L is the 1 x 1 matrix exp(entry): the same numbers without the scatter
            return NAFOutput(value, mu, torch.exp(entries).unsqueeze(-1))
        L = torch.zeros(*h.shape[:-1], m, m, dtype=h.dtype, device=h.device)
        L[..., self._tril_rows, self._tril_cols] = entries
        diagonal = torch.arange(m, device=h.device)
        L[..., diagonal, diagonal] = torch.exp(L[..., diagonal, diagonal])
        return NAFOutput(value, mu, L)

    def value(self, s: torch.Tensor, params: Sequence[torch.Tensor] | None = None) -> torch.Tensor:
        """``V(s)`` alone, shape (E, B): :meth:`forward`'s ``value`` without the other heads (the
        TD target of Algorithm 1 line 12 needs only it)."""
        return self._last_layer(s, self.params if params is None else params)[..., 0]

    def __call__(self, s: torch.Tensor) -> NAFOutput:
        return self.forward(s)

    def clone_params(self) -> list[torch.Tensor]:
        """A detached copy of the weights (the target network's theta_minus, Algorithm 1 line 3)."""
        return [p.detach().clone() for p in self.params]

    # ----------------------------------------------------------------------------------------- numpy
    def act(self, s: np.ndarray, precision: str = "float32", learners: np.ndarray | None = None) -> np.ndarray:
        """``mu(s)`` in numpy for states ``s`` of shape (E, n) → (E, m), or (E, B, n) → (E, B, m).

        numpy is several times faster than torch for this tiny per-step product. On CPU the numpy
        arrays are views of the torch weights, so they follow every optimiser step for free.
        ``precision="float64"`` evaluates the same weights in double precision (states, products and
        tanh): the policy of a controller whose precision is decided after training.

        ``learners`` (sorted indices, E' of them) evaluates those learners only: ``s`` then holds
        their states, (E', n) or (E', B, n). Every learner's product is a matrix of its own in the
        batched product, so its inputs are the same numbers, bit for bit, whichever learners are
        evaluated with it (``tests/test_network.py`` checks this).
        """
        s = np.asarray(s)
        single = s.ndim == 2
        if precision == "float64":
            h = (s[:, None, :] if single else s).astype(np.float64)
            copies = self._weights_of("float64", learners)
            mu = numpy_policy(list(zip(copies[0::2], copies[1::2])), h, self.mu_scale, self.input_dim,
                              tanh_dtype=np.float64)
            return mu[:, 0] if single else mu
        if precision != "float32":
            raise ValueError(f"precision must be 'float32' or 'float64'; got {precision!r}")
        h = (s[:, None, :] if single else s).astype(np.float32)
        if h.shape[1] >= 32:
            # Many states per learner: torch's batched GEMM beats numpy's small-matrix loop.
            with torch.no_grad():
                out = self._last_layer(torch.from_numpy(h).to(self.device), self._weights_of("torch", learners))
                mu = self.mu_scale * np.tanh(out[..., 1:1 + self.input_dim].cpu().numpy().astype(np.float64))
            return mu[:, 0] if single else mu
        views = self._weights_of("float32", learners)
        mu = numpy_policy(list(zip(views[0::2], views[1::2])), h, self.mu_scale, self.input_dim)
        return mu[:, 0] if single else mu

    def _weights_of(self, kind: str, learners: np.ndarray | None) -> list:
        """The weights ``act`` multiplies by: numpy float32 views, float64 copies or the torch
        tensors, of all learners or of ``learners`` only (a copy, kept until the weights change:
        a closed loop asks for the same learners step after step)."""
        weights = {"float32": self._numpy_weights, "float64": self._float64_weights,
                   "torch": lambda: self.params}[kind]()
        if learners is None:
            return weights
        key = (kind, np.asarray(learners, dtype=np.int64).tobytes())
        if self._subset_key != key:
            rows = np.asarray(learners, dtype=np.int64)
            if kind == "torch":
                index = torch.from_numpy(rows).to(self.device)
                subset = [w.detach().index_select(0, index) for w in weights]
            else:
                subset = [w[rows] for w in weights]
            self._subset_key, self._subset = key, subset
        return self._subset

    def _numpy_weights(self) -> list[np.ndarray]:
        if self.device.type == "cpu":
            if self._numpy_views is None:
                self._numpy_views = [p.detach().numpy() for p in self.params]
            return self._numpy_views
        if self._numpy_views is None:
            self._numpy_views = [p.detach().cpu().numpy() for p in self.params]
        return self._numpy_views

    def _float64_weights(self) -> list[np.ndarray]:
        if self._float64_copies is None:
            self._float64_copies = [p.detach().cpu().numpy().astype(np.float64) for p in self.params]
        return self._float64_copies

    def weights_changed(self) -> None:
        """Call after an optimiser step: off the CPU the numpy copies must be refreshed, and the
        float64 copies always."""
        self._float64_copies = None
        self._subset_key, self._subset = None, []
        if self.device.type != "cpu":
            self._numpy_views = None

    def evaluate(self, s: np.ndarray) -> dict:
        """V, mu and P for states ``s`` of shape (E, B, n) in numpy, without gradients."""
        with torch.no_grad():
            out = self.forward(torch.as_tensor(np.array(s, dtype=np.float32), device=self.device))
            return {"value": out.value.cpu().numpy(), "mu": out.mu.cpu().numpy(), "P": out.P.cpu().numpy()}

    # -------------------------------------------------------------------------------------- learners
    def learner_params(self, i: int) -> list[torch.Tensor]:
        """Learner i's weights, each of shape (1, in, out), detached and on the CPU."""
        return [p.detach()[i:i + 1].cpu().clone() for p in self.params]

    @classmethod
    def from_params(cls, params: Sequence[torch.Tensor], state_dim: int, input_dim: int,
                    hidden: Sequence[int] = (32, 32, 32), mu_scale: float = 2.0,
                    device: str | torch.device = "cpu") -> "NAFEnsemble":
        """An ensemble holding the weights ``params`` (stored or copied; in the order and shapes of
        :attr:`params`, learner i in row i)."""
        network = cls([np.random.default_rng(0) for _ in range(len(params[0]))], state_dim, input_dim, hidden,
                      mu_scale, device)                                  # drawn, then replaced
        network.load_learner_params(params)
        return network

    def of_learners(self, rows: Sequence[int]) -> "NAFEnsemble":
        """A new ensemble of copies of the learners ``rows`` (learner ``rows[j]`` in row j), which
        computes the same numbers for each of them (every learner's product is a matrix of its own)."""
        rows = [int(r) for r in rows]
        return type(self).from_params([p.detach()[rows] for p in self.params], self.state_dim, self.input_dim,
                                      self.hidden, self.mu_scale, self.device)

    def reinitialise(self, rows: Sequence[int], generators: Sequence[np.random.Generator]) -> None:
        """Draw fresh starting weights for the learners ``rows``, learner ``rows[j]`` from
        ``generators[j]``, exactly as a new ensemble of those generators would start."""
        fresh = NAFEnsemble(generators, self.state_dim, self.input_dim, self.hidden, self.mu_scale, self.device)
        with torch.no_grad():
            for own, new in zip(self.params, fresh.params):
                own[list(rows)] = new.detach()
        self.weights_changed()

    def load_learner_params(self, params: Sequence[torch.Tensor]) -> None:
        """Replace the weights of all learners by ``params`` (shapes must match exactly)."""
        if len(params) != len(self.params):
            raise ValueError(f"expected {len(self.params)} weight tensors, got {len(params)}")
        with torch.no_grad():
            for own, new in zip(self.params, params):
                if tuple(own.shape) != tuple(new.shape):
                    raise ValueError(f"weight of shape {tuple(new.shape)} does not fit {tuple(own.shape)}")
                own.copy_(new.to(own.device, own.dtype))
        self.weights_changed()
