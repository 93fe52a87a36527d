"""A training result as flat arrays and back: the form a worker process sends
(:mod:`chaos_naf.runs.parallel`) and the result cache stores (:mod:`chaos_naf.runs.cache`).

``result_to_arrays`` writes ``history/<name>`` (M, E), ``final/<name>`` (E, ...), ``param/<i>``
(E, in, out) and the per-learner records of the method's result class (E, ...), and a ``meta``
entry (JSON text) with the seeds, the trained seeds, the wall time and the region.
:func:`check_result_arrays` says in one line what is wrong with arrays that claim to be a result.
"""
from __future__ import annotations

import dataclasses
import json
from typing import Sequence

import numpy as np
import torch

from ..ours.methods import METHODS, Config
from ..paper.algorithm import HISTORY_KEYS, TrainingResult
from ..paper.compiled import ensemble_for
from ..paper.network import tril_size
from ..paper.task import Task

__all__ = ["extra_fields", "result_to_arrays", "result_from_arrays", "check_result_arrays", "merge_arrays",
           "split_arrays"]


def extra_fields(kind: type) -> list[str]:
    """The per-learner arrays a method's result class adds to :class:`TrainingResult`'s fields."""
    base = {f.name for f in dataclasses.fields(TrainingResult)}
    return [f.name for f in dataclasses.fields(kind) if f.name not in base]


def result_to_arrays(result: TrainingResult) -> dict:
    """``result`` as name → numpy array (the region and the seeds in a JSON ``meta`` entry)."""
    arrays = {f"history/{k}": np.asarray(v) for k, v in result.history.items()}
    arrays.update({f"final/{k}": np.asarray(v) for k, v in result.final.items()})
    arrays.update({f"param/{i}": p.detach().cpu().numpy() for i, p in enumerate(result.network.params)})
    for name in ["bias", *extra_fields(type(result))]:
        if getattr(result, name) is not None:
            arrays[name] = np.asarray(getattr(result, name))
    meta = {"seeds": [int(s) for s in result.seeds], "trained_seeds": [int(s) for s in result.trained_seeds],
            "wall_time_s": float(result.wall_time_s), "region": result.task.region.to_dict()}
    arrays["meta"] = np.array(json.dumps(meta))
    return arrays


def check_result_arrays(meta: dict, arrays: dict, config: Config, seeds: list, state_dim: int,
                        input_dim: int) -> None:
    """A ``ValueError`` (one line) where ``meta`` and ``arrays`` (without ``meta``) are not a result
    of ``config.method`` for ``seeds`` on a system of these dimensions."""
    kind = METHODS[config.method].result_type
    E = len(seeds)
    if meta.get("seeds") != seeds:
        raise ValueError(f"it holds seeds {meta.get('seeds')!r}, not {seeds}")
    trained = meta.get("trained_seeds")
    if not (isinstance(trained, list) and len(trained) == E
            and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in trained)):
        raise ValueError("its trained seeds are not one integer per learner")
    wall = meta.get("wall_time_s")
    if not (isinstance(wall, (int, float)) and not isinstance(wall, bool) and np.isfinite(wall) and wall >= 0):
        raise ValueError("its wall time is not a number >= 0")
    widths = [state_dim, *config.hidden, 1 + input_dim + tril_size(input_dim)]
    expected = [shape for a, b in zip(widths[:-1], widths[1:]) for shape in ((E, a, b), (E, 1, b))]
    stored = sum(1 for name in arrays if name.startswith("param/"))
    params = [arrays.get(f"param/{i}") for i in range(len(expected))]
    if stored != len(expected) or any(p is None for p in params):
        raise ValueError(f"it holds {stored} weight arrays, expected {len(expected)}")
    for i, (p, shape) in enumerate(zip(params, expected)):
        if p.shape != shape or p.dtype != np.float32 or not np.all(np.isfinite(p)):
            raise ValueError(f"weight array {i} has shape {p.shape} and dtype {p.dtype} (expected {shape}, float32, "
                             f"finite)")
    history = {name.split("/", 1)[1]: a for name, a in arrays.items() if name.startswith("history/")}
    missing = [k for k in HISTORY_KEYS if k not in history]
    if missing:
        raise ValueError(f"its history lacks {', '.join(missing)}")
    for name, values in history.items():
        if values.ndim != 2 or values.shape[1] != E or values.dtype.kind not in "fiub":
            raise ValueError(f"its history {name!r} has shape {values.shape}, expected (M, {E})")
    final = {name.split("/", 1)[1]: a for name, a in arrays.items() if name.startswith("final/")}
    if "capture_fraction" not in final:
        raise ValueError("its final metrics lack capture_fraction")
    for name, values in final.items():
        if values.ndim < 1 or values.shape[0] != E or values.dtype.kind not in "fiub":
            raise ValueError(f"its final metric {name!r} has shape {values.shape}, expected ({E}, ...)")
    optional = ["bias", *extra_fields(kind)]
    for name in optional:
        if name in arrays and (arrays[name].ndim < 1 or arrays[name].shape[0] != E):
            raise ValueError(f"its {name!r} has shape {arrays[name].shape}, expected ({E}, ...)")
    if "bias" in arrays and (arrays["bias"].shape != (E, input_dim) or not np.all(np.isfinite(arrays["bias"]))):
        raise ValueError(f"its bias is not finite of shape ({E}, {input_dim})")
    unknown = sorted(name for name in arrays if not name.startswith(("param/", "history/", "final/"))
                     and name not in optional and name != "meta")
    if unknown:
        raise ValueError(f"it holds arrays this method does not record: {', '.join(unknown)}")


def result_from_arrays(arrays: dict, config: Config, task: Task) -> TrainingResult:
    """The result :func:`result_to_arrays` wrote, of the class ``config.method`` returns."""
    kind = METHODS[config.method].result_type
    meta = json.loads(str(arrays["meta"]))
    n_params = sum(1 for k in arrays if k.startswith("param/"))
    params = [torch.from_numpy(np.array(arrays[f"param/{i}"])) for i in range(n_params)]
    network = ensemble_for(config, task.system, params, config.device)
    history = {k.split("/", 1)[1]: np.asarray(v) for k, v in arrays.items() if k.startswith("history/")}
    final = {k.split("/", 1)[1]: np.asarray(v) for k, v in arrays.items() if k.startswith("final/")}
    optional = {name: np.asarray(arrays[name]) for name in ["bias", *extra_fields(kind)] if name in arrays}
    return kind(config, list(meta["seeds"]), task, network, history, final, float(meta["wall_time_s"]),
                trained_seeds=[int(s) for s in meta["trained_seeds"]], **optional)


def merge_arrays(parts: Sequence[dict]) -> dict:
    """The arrays of consecutive chunks of learners as the arrays of one run: per-learner records
    concatenated along the learner axis (axis 1 of histories (M, E), axis 0 otherwise)."""
    merged = {}
    for key in parts[0]:
        if key == "meta":
            metas = [json.loads(str(part["meta"])) for part in parts]
            merged["meta"] = np.array(json.dumps({
                "seeds": [s for m in metas for s in m["seeds"]],
                "trained_seeds": [s for m in metas for s in m["trained_seeds"]],
                "wall_time_s": max(m["wall_time_s"] for m in metas), "region": metas[0]["region"]}))
        else:
            merged[key] = np.concatenate([part[key] for part in parts], axis=1 if key.startswith("history/") else 0)
    return merged


def split_arrays(arrays: dict, parts: int) -> list[dict]:
    """The arrays of one run as those of ``parts`` consecutive chunks of its learners (as even as
    ``np.array_split`` makes them): what :func:`merge_arrays` joins again."""
    meta = json.loads(str(arrays["meta"]))
    chunks = np.array_split(np.arange(len(meta["seeds"])), parts)
    out = []
    for rows in chunks:
        part = {key: value[:, rows] if key.startswith("history/") else value[rows]
                for key, value in arrays.items() if key != "meta"}
        part["meta"] = np.array(json.dumps({**meta, "seeds": [meta["seeds"][i] for i in rows],
                                            "trained_seeds": [meta["trained_seeds"][i] for i in rows]}))
        out.append(part)
    return out
