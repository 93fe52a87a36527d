"""The controller file (chaos_naf.paper.controller): same policy as the trained network, a control
law of the closed-loop engine, a safe and strict file format."""
from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
import pytest
import torch

import chaos_naf
from chaos_naf.paper.algorithm import train
from chaos_naf.paper.controller import FORMAT, FORMAT_VERSION, Controller, ControllerFileError
from chaos_naf.paper.evaluation import ControlLaw, closed_loop, grid_over_region, simulate
from chaos_naf.paper.region import BoxRegion
from chaos_naf.paper.systems import GumowskiMira


@pytest.fixture(scope="module")
def result(tiny_config, tiny_task):
    return train(tiny_config, seeds=[3, 4], task=tiny_task, progress=False)


@pytest.fixture(scope="module")
def saved(result, tmp_path_factory):
    path = tmp_path_factory.mktemp("controller") / "learner.pt"
    Controller.from_training(result, 1).save(path)
    return path


def _states(region, count=64, seed=0):
    """States in the map's coordinates: most inside D, some outside."""
    rng = np.random.default_rng(seed)
    centre, half = np.asarray(region.center), region.half_width
    return centre + rng.uniform(-1.5, 1.5, size=(count, 2)) * half


def test_policy_matches_the_trained_network(result):
    grid = grid_over_region(result.task.region, 9)
    mu = result.network.evaluate(np.broadcast_to(grid, (2, *grid.shape)))["mu"]
    for i in range(2):
        controller = Controller.from_training(result, i)
        np.testing.assert_allclose(controller.policy(grid), mu[i], rtol=0, atol=1e-5)


def test_call_is_eq5_with_zero_input_outside_D(result):
    controller = Controller.from_training(result, 0)
    region = result.task.region
    x = _states(region)
    inside = region.contains(x)
    assert inside.any() and (~inside).any()
    u = controller(x)
    assert u.shape == (len(x),)
    assert np.all(u[~inside] == 0.0)
    np.testing.assert_allclose(u[inside], controller.policy(x[inside] - np.asarray(region.center))[:, 0])
    assert np.all(np.abs(u) <= controller.mu_scale)
    single = controller(x[0])
    assert np.ndim(single) == 0 and np.isclose(single, u[0], atol=1e-6)


def test_bias_is_removed_from_mu(result):
    biased = dataclasses.replace(result, bias=np.array([[0.25], [-0.5]]))
    plain, shifted = Controller.from_training(result, 1), Controller.from_training(biased, 1)
    assert shifted.bias.tolist() == [-0.5]
    x = _states(result.task.region)
    inside = result.task.region.contains(x)
    np.testing.assert_allclose(shifted(x)[inside], plain(x)[inside] + 0.5)
    assert np.all(shifted(x)[~inside] == 0.0)


def test_metadata(result):
    controller = Controller.from_training(result, 1)
    meta = controller.metadata
    assert meta["seed"] == 4
    assert meta["fixed_point"] == list(result.task.region.center)
    assert meta["region"] == result.task.region.to_dict()
    assert meta["config"] == json.loads(json.dumps(result.config.to_dict()))
    assert meta["package_version"] == chaos_naf.__version__
    assert meta["system"]["name"] == "gumowski-mira"
    assert meta["system"]["parameters"] == {"b": 0.008, "eta": -0.8, "input_gain": 0.1}
    assert meta["method"] == "paper"
    json.dumps(meta, allow_nan=False)  # JSON-clean: NaN metrics were written as null


def test_round_trip_gives_the_same_outputs(result, saved):
    original = Controller.from_training(result, 1)
    loaded = Controller.load(saved)
    x = _states(result.task.region, 256)
    np.testing.assert_array_equal(loaded(x), original(x))
    assert loaded.region == original.region
    assert loaded.mu_scale == original.mu_scale
    np.testing.assert_array_equal(loaded.bias, original.bias)
    assert loaded.metadata["seed"] == 4
    for a, b in zip(loaded.params, original.params):
        np.testing.assert_array_equal(a, b)


def test_file_layout(saved):
    payload = torch.load(saved, weights_only=True, map_location="cpu")
    assert payload["format"] == FORMAT and payload["format_version"] == FORMAT_VERSION
    meta = json.loads(payload["metadata_json"])
    assert {"fixed_point", "region", "config", "seed", "package_version", "system", "method"} <= set(meta)
    assert set(payload["tensors"]) == {"W0", "b0", "W1", "b1", "W2", "b2", "W3", "b3", "bias"}
    assert tuple(payload["tensors"]["W0"].shape) == (2, 32)
    assert tuple(payload["tensors"]["b3"].shape) == (3,)


def test_save_is_atomic_and_replaces(result, tmp_path):
    path = tmp_path / "c.pt"
    Controller.from_training(result, 0).save(path)
    Controller.from_training(result, 1).save(path)
    assert os.listdir(tmp_path) == ["c.pt"]
    assert Controller.load(path).metadata["seed"] == 4


def test_failed_save_leaves_nothing(result, tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken)
    with pytest.raises(OSError):
        Controller.from_training(result, 0).save(tmp_path / "c.pt")
    assert os.listdir(tmp_path) == []


def _rewrite(saved, tmp_path, name, change):
    payload = torch.load(saved, weights_only=True, map_location="cpu")
    change(payload)
    path = tmp_path / name
    torch.save(payload, path)
    return path


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo this must never run",))


@pytest.mark.parametrize("case", ["missing", "folder", "empty", "garbage", "truncated", "other-format",
                                  "not-a-dict", "version", "missing-tensor", "extra-tensor", "wrong-shape",
                                  "non-finite", "bad-metadata", "pickled-object"])
def test_bad_files_raise_controller_file_error(case, saved, tmp_path):
    path = tmp_path / f"{case}.pt"
    if case == "missing":
        pass
    elif case == "folder":
        path.mkdir()
    elif case == "empty":
        path.write_bytes(b"")
    elif case == "garbage":
        path.write_bytes(b"this is not a controller\n" * 10)
    elif case == "truncated":
        path.write_bytes(saved.read_bytes()[: saved.stat().st_size // 2])
    elif case == "other-format":
        torch.save({"format": "something.else", "format_version": 1}, path)
    elif case == "not-a-dict":
        torch.save([torch.zeros(2)], path)
    elif case == "version":
        path = _rewrite(saved, tmp_path, "v2.pt", lambda p: p.update(format_version=2))
    elif case == "missing-tensor":
        path = _rewrite(saved, tmp_path, "m.pt", lambda p: p["tensors"].pop("b1"))
    elif case == "extra-tensor":
        path = _rewrite(saved, tmp_path, "e.pt", lambda p: p["tensors"].update(W9=torch.zeros(2, 2)))
    elif case == "wrong-shape":
        path = _rewrite(saved, tmp_path, "s.pt", lambda p: p["tensors"].update(W1=torch.zeros(5, 32)))
    elif case == "non-finite":
        path = _rewrite(saved, tmp_path, "n.pt",
                        lambda p: p["tensors"].update(b0=torch.full_like(p["tensors"]["b0"], float("nan"))))
    elif case == "bad-metadata":
        path = _rewrite(saved, tmp_path, "j.pt", lambda p: p.update(metadata_json="{not json"))
    elif case == "pickled-object":
        torch.save({"format": FORMAT, "format_version": 1, "payload": _Evil()}, path)
    with pytest.raises(ControllerFileError) as error:
        Controller.load(path)
    assert isinstance(error.value, ValueError)
    assert str(path) in str(error.value)


def test_constructor_checks_shapes(result):
    params = Controller.from_training(result, 0).params
    region = result.task.region
    with pytest.raises(ValueError, match="W1"):
        Controller([params[0], params[1], params[2][:5], *params[3:]], 2.0, region)
    with pytest.raises(ValueError, match="pairs"):
        Controller(params[:-1], 2.0, region)
    with pytest.raises(ValueError, match="mu_scale"):
        Controller(params, float("nan"), region)
    with pytest.raises(ValueError, match="bias"):
        Controller(params, 2.0, region, bias=[0.0, 1.0])
    with pytest.raises(ValueError, match="1 \\+ m"):
        Controller([np.zeros((2, 4), np.float32), np.zeros(4, np.float32)], 2.0, region)


def test_a_hand_made_controller_with_two_inputs():
    """m = 2: output 1 + 2 + 3 units; __call__ returns (N, 2)."""
    region = BoxRegion.around([0.0, 0.0], 1.0)
    rng = np.random.default_rng(0)
    params = [rng.normal(size=(2, 8)).astype(np.float32), np.zeros(8, np.float32),
              rng.normal(size=(8, 6)).astype(np.float32), np.zeros(6, np.float32)]
    controller = Controller(params, 1.0, region)
    assert controller.input_dim == 2
    assert controller(np.array([[0.1, 0.2], [3.0, 0.0]])).shape == (2, 2)


def test_simulate_shapes_and_closed_loop(result):
    controller = Controller.from_training(result, 0)
    system = GumowskiMira()
    trajectory, inputs = simulate(controller, system, [0.2, 1.8], 50)
    assert trajectory.shape == (51, 2) and inputs.shape == (50, 1)
    np.testing.assert_array_equal(trajectory[0], [0.2, 1.8])
    for k in (0, 10, 49):
        np.testing.assert_allclose(inputs[k], controller.inputs(trajectory[k][None])[0])
        np.testing.assert_allclose(trajectory[k + 1], system.step(trajectory[k][None], inputs[k][None])[0])
    batch, batch_inputs = simulate(controller, system, np.array([[0.2, 1.8], [1.0, 0.0]]), 5)
    assert batch.shape == (6, 2, 2) and batch_inputs.shape == (5, 2, 1)
    np.testing.assert_allclose(batch[:, 0], trajectory[:6])


def test_a_controller_is_the_greedy_policy_of_its_learner_in_the_closed_loop(result):
    """The file's policy in the engine is the learner's greedy loop (u = mu(s) in D, 0 outside) up
    to float32 rounding of the forward pass; both are stateless control laws."""
    controller = Controller.from_training(result, 1)
    assert isinstance(controller, ControlLaw) and not controller.stateful
    assert (controller.state_dim, controller.input_dim) == (2, 1)
    system, region = result.task.system, result.task.region
    x0 = _states(region, 16, seed=3)
    loop = closed_loop(system, controller, x0, 1, record=True)
    s, inside = region.phi(x0)
    mu = result.network.act(np.stack([np.zeros_like(s), s]))[1]
    np.testing.assert_allclose(loop.inputs[0], np.where(inside[:, None], mu, 0.0), rtol=0, atol=1e-5)
    controller.reset(x0)   # stateless: nothing to forget
