"""A trained greedy controller as a file (Eq. 5 and Algorithm 1, line 26, without exploration).

A :class:`Controller` holds the weights of ONE learner of a :class:`~chaos_naf.network.NAFEnsemble`
and the region D it was trained on. Applied to a state ``x`` of the map it returns

``u = mu(phi(x)) - bias``  if ``x`` is in D,      ``u = 0``  otherwise,

where ``phi(x) = x - x_hat_f`` (Eq. 5), ``mu = mu_scale · tanh(·)`` is the policy head of Fig. 3 and
``bias`` is an input offset removed from the policy (zero for the paper's method). A controller of
a period-p orbit (ours, :mod:`chaos_naf.ours.periodic`) has the orbit's region instead of the box
D (:class:`~chaos_naf.paper.region.CycleRegion`): its ``phi`` is the observation of that module, ``bias`` holds one offset per orbit point (p, m),
and the metadata record the period and the estimated orbit. The forward pass is plain numpy; torch
is used only to read and write the file.

The file is one ``torch.save`` archive of plain data (read back with ``weights_only=True``, so
loading never unpickles arbitrary objects)::

    {"format": "chaos_naf.controller", "format_version": 1,
     "metadata_json": "<JSON text>",
     "tensors": {"W0": (in, out), "b0": (out,), ..., "bias": (m,)}}
"""
from __future__ import annotations

import json
import math
import os
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np
from numpy.typing import ArrayLike

from ..base.files import to_jsonable, write_atomically
from .network import numpy_policy
from .region import BoxRegion, CycleRegion
from ..base.validation import check_number

if TYPE_CHECKING:
    from .algorithm import TrainingResult

__all__ = ["Controller", "ControllerFileError", "FORMAT", "FORMAT_VERSION"]

FORMAT = "chaos_naf.controller"
FORMAT_VERSION = 1


class ControllerFileError(ValueError):
    """A controller file that is missing, unreadable, or not a chaos_naf controller of this version."""


def _output_input_dim(width: int) -> int:
    """m such that ``1 + m + m(m+1)/2 == width`` (V, mu and the entries of P_L; Fig. 3)."""
    m = 1
    while 1 + m + m * (m + 1) // 2 < width:
        m += 1
    if 1 + m + m * (m + 1) // 2 != width:
        raise ValueError(f"an output layer of {width} units is not 1 + m + m(m+1)/2 for any input dimension m")
    return m


class Controller:
    """The greedy policy of one trained learner, usable without torch or the trainer.

    ``params`` are the learner's weights in the order of :attr:`NAFEnsemble.params` without the
    leading learner axis: ``W0 (n, h1), b0 (h1,), W1 (h1, h2), ..., W_last (h, 1 + m + m(m+1)/2),
    b_last``. ``bias`` (shape (m,), default zeros) is subtracted from ``mu``.

    It is a stateless :class:`~chaos_naf.paper.evaluation.ControlLaw`: ``controller(x)`` gives the
    inputs for states of the map, so :func:`~chaos_naf.paper.evaluation.closed_loop` runs it.
    """

    stateful = False

    #: The precisions a controller's policy can be evaluated in (see ``precision``).
    PRECISIONS = ("float32", "float64")

    def __init__(self, params: Sequence[np.ndarray], mu_scale: float, region: BoxRegion,
                 bias: np.ndarray | None = None, metadata: dict | None = None, precision: str = "float32"):
        if precision not in self.PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(self.PRECISIONS)}; got {precision!r}")
        if not isinstance(region, BoxRegion) and not _is_cycle_region(region):
            raise TypeError(f"region must be a BoxRegion or a periodic orbit's CycleRegion; "
                            f"got {type(region).__name__}")
        if not (isinstance(mu_scale, (int, float, np.floating)) and math.isfinite(mu_scale) and mu_scale > 0):
            raise ValueError(f"mu_scale must be a positive finite number; got {mu_scale!r}")
        params = [np.asarray(p) for p in params]
        if len(params) < 2 or len(params) % 2:
            raise ValueError(f"params must be pairs (W, b) of at least one layer; got {len(params)} arrays")
        weights, biases = [], []
        width = region.obs_dim
        for layer in range(len(params) // 2):
            W, b = params[2 * layer], params[2 * layer + 1]
            if W.ndim != 2 or W.shape[0] != width:
                raise ValueError(f"W{layer} must have shape ({width}, out); got {W.shape}")
            if b.shape != (W.shape[1],):
                raise ValueError(f"b{layer} must have shape ({W.shape[1]},); got {b.shape}")
            for name, array in ((f"W{layer}", W), (f"b{layer}", b)):
                if not np.issubdtype(array.dtype, np.floating) or not np.all(np.isfinite(array)):
                    raise ValueError(f"{name} must hold finite floating-point numbers")
            weights.append(np.ascontiguousarray(W, dtype=np.float32))
            biases.append(np.ascontiguousarray(b, dtype=np.float32))
            width = W.shape[1]
        self.input_dim = _output_input_dim(width)
        self.state_dim = region.dim
        m = self.input_dim
        #: one offset (m,), or one per point of a periodic orbit (p, m)
        shape = (region.period, m) if _is_cycle_region(region) else (m,)
        bias = np.zeros(shape) if bias is None else np.asarray(bias, dtype=float)
        if bias.size == int(np.prod(shape)):
            bias = bias.reshape(shape)
        if bias.shape != shape or not np.all(np.isfinite(bias)):
            raise ValueError(f"bias must hold {shape} finite number(s); got {np.asarray(bias).tolist()}")
        self._weights, self._biases = weights, biases
        #: "float32": the network's own precision (products in float32, tanh in float64);
        #: "float64": the same weights evaluated in double precision (the bias-removal method's)
        self.precision = precision
        self._layers = list(zip(weights, biases)) if precision == "float32" else [
            (W.astype(np.float64), b.astype(np.float64)) for W, b in zip(weights, biases)]
        self.mu_scale = float(mu_scale)
        self.region = region
        self.bias = bias
        self.metadata = to_jsonable(dict(metadata or {}))

    # ------------------------------------------------------------------------------------ policy
    @property
    def params(self) -> list[np.ndarray]:
        """The weights, ``[W0, b0, W1, b1, ...]`` (copies)."""
        return [a.copy() for pair in zip(self._weights, self._biases) for a in pair]

    @property
    def fixed_point(self) -> np.ndarray:
        """The estimate x_hat_f: the centre of D (for a periodic orbit, its first estimated point)."""
        if _is_cycle_region(self.region):
            return self.region.points[0].copy()
        return np.asarray(self.region.center, dtype=float)

    @property
    def period(self) -> int:
        """The period of the orbit the controller holds (1: a fixed point)."""
        return self.region.period if _is_cycle_region(self.region) else 1

    @property
    def orbit(self) -> np.ndarray:
        """The estimated orbit x_hat_1..x_hat_p, (p, n) (the fixed point's estimate for p = 1)."""
        return self.region.points.copy() if _is_cycle_region(self.region) else self.fixed_point[None, :]

    def policy(self, s: ArrayLike) -> np.ndarray:
        """``mu(s) - bias`` for transformed states ``s`` of shape (..., n) → (..., m); no check of D."""
        h = np.asarray(s, dtype=np.float32 if self.precision == "float32" else np.float64)
        width = self.region.obs_dim
        if h.shape[-1] != width:
            raise ValueError(f"states must have shape (..., {width}); got {h.shape}")
        mu = numpy_policy(self._layers, h, self.mu_scale, self.input_dim, tanh_dtype=np.float64)
        if self.bias.ndim == 2:   # a periodic orbit: the offset of the point the observation refers to
            return mu - self.bias[self.region.index_of(s)]
        return mu - self.bias

    def inputs(self, x: ArrayLike) -> np.ndarray:
        """Eq. (5) and Algorithm 1 line 26 for states ``x`` of shape (N, n): inputs of shape (N, m)."""
        x = np.asarray(x, dtype=float)
        if x.ndim != 2 or x.shape[1] != self.state_dim:
            raise ValueError(f"states must have shape (N, {self.state_dim}); got {x.shape}")
        s, inside = self.region.phi(x)
        u = self.policy(s)
        u[~inside] = 0.0
        return u

    def reset(self, x0: ArrayLike) -> None:
        """Nothing to forget: the input depends on the current state only."""

    def __call__(self, x: ArrayLike) -> np.ndarray:
        """Inputs for states ``x`` of shape (N, n) in the map's own coordinates: shape (N,) when
        m == 1, else (N, m). A single state of shape (n,) gives a scalar (m == 1) or shape (m,)."""
        x = np.asarray(x, dtype=float)
        single = x.ndim == 1
        u = self.inputs(x[None, :] if single else x)
        if self.input_dim == 1:
            u = u[:, 0]
        return u[0] if single else u

    def __repr__(self) -> str:
        widths = [self.region.obs_dim] + [W.shape[1] for W in self._weights]
        return (f"Controller(layers={widths}, mu_scale={self.mu_scale}, period={self.period}, "
                f"orbit={self.orbit.tolist()}, bias={self.bias.tolist()})")

    # ---------------------------------------------------------------------------------- training
    @classmethod
    def from_training(cls, result: TrainingResult, i: int) -> "Controller":
        """Learner ``i`` of a :class:`~chaos_naf.trainer.TrainingResult` as a controller."""
        from ..base.version import __version__

        n_learners = result.network.n_learners
        if not (isinstance(i, (int, np.integer)) and 0 <= i < n_learners):
            raise IndexError(f"learner index must lie in 0..{n_learners - 1}; got {i!r}")
        params = []
        for k, p in enumerate(result.network.learner_params(int(i))):
            array = p.numpy()[0]
            params.append(array if k % 2 == 0 else array.reshape(-1))
        config, task = result.config, result.task
        bias = None if result.bias is None else np.asarray(result.bias[i], dtype=float)
        system = task.system
        metadata = {
            "fixed_point": _estimated_orbit(task.region)[0],
            "period": len(_estimated_orbit(task.region)),
            "orbit": _estimated_orbit(task.region),
            "region": task.region.to_dict(),
            "config": config.to_dict(),
            "seed": int(result.seeds[i]),
            "learner_index": int(i),
            "package_version": __version__,
            "system": {"name": system.name, "class": type(system).__name__,
                       "parameters": system.parameters()},
            "method": config.method,
            "mu_scale": float(config.mu_scale),
            "bias": None if bias is None else bias.tolist(),
        }
        metadata.update(result.learner_record(int(i)))
        if result.final:
            metadata["final_metrics"] = {k: np.asarray(v)[i] for k, v in result.final.items()}
        return cls(params, config.mu_scale, task.region, bias=bias, metadata=metadata,
                   precision=result.controller_precision)

    # -------------------------------------------------------------------------------------- file
    def save(self, path: str | os.PathLike) -> Path:
        """Write the controller to ``path`` atomically (a temporary file in the same folder, then
        ``os.replace``): a reader never sees a half-written file. Returns the path."""
        import torch

        path = Path(path)
        metadata = dict(self.metadata)
        metadata["region"] = self.region.to_dict()
        metadata["mu_scale"] = self.mu_scale
        metadata["bias"] = self.bias.tolist()
        metadata["precision"] = self.precision
        tensors = {}
        for layer, (W, b) in enumerate(zip(self._weights, self._biases)):
            tensors[f"W{layer}"] = torch.from_numpy(W.copy())
            tensors[f"b{layer}"] = torch.from_numpy(b.copy())
        tensors["bias"] = torch.from_numpy(self.bias.astype(np.float64))
        payload = {"format": FORMAT, "format_version": FORMAT_VERSION,
                   "metadata_json": json.dumps(to_jsonable(metadata), allow_nan=False, sort_keys=True),
                   "tensors": tensors}
        write_atomically(path, lambda stream: torch.save(payload, stream))
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Controller":
        """Read a file written by :meth:`save`. Raises :class:`ControllerFileError` for a missing,
        corrupt or truncated file, a file of another format or version, or wrong tensors."""
        import torch

        if not isinstance(path, (str, os.PathLike)):
            raise ControllerFileError(f"a controller file is named by a path; got {type(path).__name__}")
        path = Path(path)
        where = f"controller file {str(path)!r}"
        if not path.exists():
            raise ControllerFileError(f"{where} does not exist")
        if not path.is_file():
            raise ControllerFileError(f"{where} is not a file")
        try:
            with warnings.catch_warnings():  # a damaged archive is reported below, in one line
                warnings.simplefilter("ignore")
                payload = torch.load(path, weights_only=True, map_location="cpu")
        except Exception as error:  # torch raises many kinds for a damaged archive
            text = str(error).strip()
            reason = type(error).__name__ + (f": {text.splitlines()[0][:160]}" if text else "")
            raise ControllerFileError(f"{where} is not a readable controller file: expected a torch.save "
                                      f"archive of plain data (the file is corrupt, truncated or of another "
                                      f"kind; {reason})") from error
        if not isinstance(payload, dict) or payload.get("format") != FORMAT:
            found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
            raise ControllerFileError(f"{where} is not a chaos_naf controller: expected format {FORMAT!r}, "
                                      f"found {found!r}")
        if payload.get("format_version") != FORMAT_VERSION:
            raise ControllerFileError(f"{where} has format_version {payload.get('format_version')!r}; "
                                      f"this version of chaos_naf reads format_version {FORMAT_VERSION}")
        try:
            metadata = json.loads(payload["metadata_json"])
            if not isinstance(metadata, dict):
                raise TypeError("metadata_json is not a JSON object")
            region = checked_region(metadata["region"])
            mu_scale = check_number("mu_scale", metadata["mu_scale"], low=0, low_open=True)
        except (KeyError, TypeError, ValueError, RecursionError) as error:
            reason = " ".join(str(error).split())[:300]
            raise ControllerFileError(f"{where} has invalid metadata: expected a JSON object with 'region' "
                                      f"(finite centre and corners, low <= centre <= high) and a positive "
                                      f"'mu_scale' ({reason})") from None
        tensors = payload.get("tensors")
        if not isinstance(tensors, dict) or not all(isinstance(t, torch.Tensor) for t in tensors.values()):
            raise ControllerFileError(f"{where} has no 'tensors' dictionary of tensors")
        layers = 0
        while f"W{layers}" in tensors:
            layers += 1
        expected = {f"{kind}{layer}" for layer in range(layers) for kind in "Wb"} | {"bias"}
        if layers == 0 or set(tensors) != expected:
            raise ControllerFileError(f"{where} has tensors {sorted(tensors)}; expected W0, b0, ..., "
                                      f"W{{L-1}}, b{{L-1}} and bias")
        try:
            arrays = {name: _plain_array(tensor) for name, tensor in tensors.items()}
        except ValueError as error:
            raise ControllerFileError(f"{where} holds tensors that are not dense real numbers: {error}") from None
        params = []
        for layer in range(layers):
            params += [arrays[f"W{layer}"], arrays[f"b{layer}"]]
        try:
            controller = cls(params, mu_scale, region, bias=arrays["bias"], metadata=metadata,
                             precision=metadata.get("precision", "float32"))
        except (TypeError, ValueError) as error:
            raise ControllerFileError(f"{where} holds inconsistent weights: {error}") from None
        with np.errstate(all="ignore"):
            probe = controller.policy(_probe_states(region))
        if not np.all(np.isfinite(probe)):
            raise ControllerFileError(f"{where} holds weights whose inputs are not finite on D (overflowing "
                                      f"or cancelling layers); it cannot control the system")
        return controller


def _estimated_orbit(region) -> list:
    """The estimated points the region is built around: [x_hat_f] for D, x_hat_1..x_hat_p for an orbit."""
    return region.points.tolist() if _is_cycle_region(region) else [list(region.center)]


def _is_cycle_region(region) -> bool:
    return isinstance(region, CycleRegion)


def checked_region(data):
    """A stored region (of a controller file, of a cached result) from its dict, checked: finite,
    the same dimension throughout, low <= centre <= high (a periodic orbit's: finite points and
    half-width, boxes apart); ValueError (or KeyError, TypeError) otherwise."""
    if isinstance(data, dict) and data.get("kind") == "cycle":
        return CycleRegion.from_dict(data)
    region = BoxRegion.from_dict(data)
    center, low, high = (np.asarray(v, dtype=float) for v in (region.center, region.low, region.high))
    if not (center.ndim == 1 and center.size >= 1 and center.shape == low.shape == high.shape):
        raise ValueError(f"the region's centre and corners must have one length; got {data!r}")
    if not (np.all(np.isfinite(center)) and np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        raise ValueError(f"the region must be finite; got {data!r}")
    if not (np.all(low < high) and np.all(low <= center) and np.all(center <= high)):
        raise ValueError(f"the region must satisfy low < high and low <= centre <= high; got {data!r}")
    return region


def _plain_array(tensor) -> np.ndarray:
    """A dense, real torch tensor as a numpy array (half precision widened to float32)."""
    import torch

    if tensor.layout != torch.strided or tensor.is_quantized or tensor.is_complex() or tensor.device.type != "cpu":
        raise ValueError(f"a tensor of layout {tensor.layout}, dtype {tensor.dtype} on {tensor.device}")
    tensor = tensor.detach()
    if tensor.dtype in (torch.bfloat16, torch.float16):
        tensor = tensor.to(torch.float32)
    try:
        return tensor.numpy().copy()
    except (RuntimeError, TypeError) as error:
        raise ValueError(f"a tensor of dtype {tensor.dtype} ({' '.join(str(error).split())[:120]})") from None


def _probe_states(region) -> np.ndarray:
    """States of D' where a loaded controller must give finite inputs: the centre, corners (up to
    1024) and 256 fixed pseudo-random points (a periodic orbit's: a grid over every box)."""
    if _is_cycle_region(region):
        return region.observation_grid(5)
    low = np.asarray(region.low, dtype=float) - np.asarray(region.center, dtype=float)
    high = np.asarray(region.high, dtype=float) - np.asarray(region.center, dtype=float)
    n = low.size
    corners = np.array(np.meshgrid(*[[0.0, 1.0]] * min(n, 10), indexing="ij")).reshape(min(n, 10), -1).T
    corners = np.concatenate([corners, np.zeros((len(corners), n - min(n, 10)))], axis=1)
    inside = np.random.default_rng(0).uniform(size=(256, n))
    fractions = np.concatenate([np.full((1, n), 0.5), corners, inside])
    return low + fractions * (high - low)
