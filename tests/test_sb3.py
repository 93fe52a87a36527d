"""The SB3 adapter of chapter 12 (:mod:`chaos_naf.ours.sb3`): SB3's own actors, seen as the package
sees a NAF's policy (a few seconds; no training)."""
from __future__ import annotations

import gymnasium
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from chaos_naf import Config  # noqa: E402
from chaos_naf.ours.fixed_point_probe import closed_loop_fixed_point  # noqa: E402
from chaos_naf.ours.sb3 import ENV_ID, PreparedStarts, SB3Actors, actor_layers, sb3_settings  # noqa: E402
from chaos_naf.paper.evaluation import grid_over_region  # noqa: E402


def _model(algorithm, config, task, seed=0):
    import stable_baselines3

    env = gymnasium.make(ENV_ID, config=config, task=task)
    kwargs = sb3_settings(algorithm, "paper", config)
    kwargs.pop("action_noise", None)
    kwargs["buffer_size"] = 1000
    return getattr(stable_baselines3, algorithm)("MlpPolicy", env, seed=seed, device="cpu", **kwargs)


@pytest.fixture(scope="module", params=["TD3", "SAC"])
def model_and_actors(request, tiny_config, tiny_task):
    """An untrained SB3 agent (its random initial actor) and the adapter of its actor, twice
    stacked as two learners: the second with its weights scaled, so the two differ."""
    model = _model(request.param, tiny_config, tiny_task)
    layers = actor_layers(model)
    other = [p * np.float32(1.5) for p in layers]
    return model, SB3Actors([layers, other], tiny_config.mu_scale, 1), other


def test_the_adapter_is_sb3s_predict(model_and_actors, tiny_task):
    model, actors, _ = model_and_actors
    s = grid_over_region(tiny_task.region, 11).astype(np.float32)
    predicted, _ = model.predict(s, deterministic=True)
    ours = actors.act(np.stack([s, s]))[0]
    assert predicted.shape == ours.shape == (len(s), 1)
    assert np.abs(ours - predicted).max() < 1e-5
    assert np.abs(actors.act(s[:1][None].repeat(2, 0)[:, 0])[0] - predicted[0]).max() < 1e-5  # (E, n) states


def test_float64_is_the_same_function(model_and_actors, tiny_task):
    _, actors, _ = model_and_actors
    s = np.stack([grid_over_region(tiny_task.region, 9)] * 2)
    single, double = actors.act(s, "float32"), actors.act(s, "float64")
    assert double.dtype == np.float64 and np.abs(single - double).max() < 1e-6
    assert not np.array_equal(single, double)       # really evaluated in another precision
    with pytest.raises(ValueError, match="precision"):
        actors.act(s, "float16")


def test_controllers_act_inside_d_and_give_zero_outside(model_and_actors, tiny_task):
    _, actors, _ = model_and_actors
    region = tiny_task.region
    bias = np.array([[0.01], [-0.02]])
    inside = np.asarray(region.center) + grid_over_region(region, 5) * 0.9
    outside = np.asarray(region.center) + np.array([[3.0, 0.0], [0.0, -2.5], [region.half_width[0] * 1.01, 0.0]])
    for i, controller in enumerate(actors.controllers(region, bias, precision="float64")):
        u_in = controller.inputs(inside)
        expected = actors.act(np.stack([inside - region.center] * 2), "float64")[i] - bias[i]
        assert np.abs(u_in - expected).max() < 1e-12
        assert np.all(controller.inputs(outside) == 0.0)


def test_stacked_learners_keep_their_own_weights(model_and_actors, tiny_task):
    _, actors, other = model_and_actors
    alone = SB3Actors([other], actors.mu_scale, 1)
    s = np.stack([grid_over_region(tiny_task.region, 5)] * 2)
    assert np.array_equal(actors.act(s)[1], alone.act(s[:1])[0])
    assert actors.n_learners == len(actors) == 2 and actors.params[-1].shape == (2, 3)   # NAF's (V, mu, L)


def test_the_fixed_point_probe_takes_sb3_actors(model_and_actors, tiny_task):
    _, actors, _ = model_and_actors
    config = Config.for_method("bias-removal", probe_steps=20, probe_refinements=1)
    found = closed_loop_fixed_point(tiny_task, actors, config)
    assert found.estimates.shape == (2, 2) and found.bias.shape == (2, 1)
    assert found.history.shape[:2] == (2, 1 + len(config.probe_spacings) + 1)


def test_prepared_starts_are_the_environments_own(tiny_config, tiny_task):
    """Batched, the starts are bitwise those the environment's reset draws one at a time."""
    plain = gymnasium.make(ENV_ID, config=tiny_config, task=tiny_task)
    prepared = PreparedStarts(gymnasium.make(ENV_ID, config=tiny_config, task=tiny_task), batch=7)
    for env in (plain, prepared):
        env.reset(seed=3)
    for _ in range(10):   # across a batch boundary
        a, _ = plain.reset()
        b, _ = prepared.reset()
        assert np.array_equal(plain.unwrapped.state, prepared.unwrapped.state) and np.array_equal(a, b)
    given, _ = prepared.reset(options={"x0": list(tiny_task.region.center)})
    assert np.all(given == 0)


def test_evaluations_are_cached_by_what_determines_them(model_and_actors, tiny_task, tiny_config, tmp_path):
    from chaos_naf.runs.evaluations import evaluate_controllers, evaluation_starts, with_bias
    from chaos_naf.runs.sb3_runs import outcome_row

    _, actors, _ = model_and_actors
    starts = evaluation_starts(tiny_task, tiny_config, 4, 0)
    groups = {"plain": actors.controllers(tiny_task.region),
              "biased": with_bias(actors.controllers(tiny_task.region), [[0.1], [0.1]], "float64")}
    first = evaluate_controllers(tiny_task.system, groups, starts, 30, tmp_path, target=[1.0, 0.0])
    again = evaluate_controllers(tiny_task.system, groups, starts, 30, tmp_path, target=[1.0, 0.0])
    assert not any(hit for _, hit in first.values()) and all(hit for _, hit in again.values())
    assert len(list(tmp_path.glob("evaluation-*.npz"))) == 2          # the bias is part of the key
    for name in groups:
        assert np.array_equal(first[name][0]["final_state"], again[name][0]["final_state"])
        assert first[name][0]["final_state"].shape == (2, 4, 2)
        row = outcome_row(first[name][0])
        assert row["learners"] == 2 and 0 <= row["captures"] <= 2


@pytest.mark.parametrize("kind", ["sb3", "naf"])
def test_probes_in_pieces_are_the_probe_of_the_whole(kind, model_and_actors, tiny_task, tiny_config, tmp_path,
                                                     monkeypatch):
    """Chapter 12 probes a network in pieces of learners, cached and computed on every core: the
    numbers are bitwise those of one probe of the whole network, and a second call reads them."""
    from chaos_naf.paper.network import NAFEnsemble
    from chaos_naf.runs import evaluations

    _, actors, _ = model_and_actors
    if kind == "sb3":
        network = SB3Actors([[p * np.float32(1 + 0.1 * i) for p in actors.learner(0)] for i in range(5)],
                            actors.mu_scale, 1)
    else:
        network = NAFEnsemble([np.random.default_rng(i) for i in range(5)], 2, 1, tiny_config.hidden,
                              tiny_config.mu_scale)
    config = Config.for_method("bias-removal", probe_steps=20, probe_refinements=1)
    whole = closed_loop_fixed_point(tiny_task, network, config)
    monkeypatch.setattr(evaluations, "PROBE_PIECE", 2)
    for workers, cache, read in ((1, tmp_path / "one", False), (2, tmp_path / "two", False),
                                 (2, tmp_path / "two", True)):
        [(found, hit)] = evaluations.probe_fixed_points({"net": network}, tiny_task, config, cache, workers).values()
        assert hit == read
        for field in found._fields:
            assert np.array_equal(getattr(found, field), getattr(whole, field), equal_nan=True), field
    assert len(list((tmp_path / "two").glob("probe-*.npz"))) == 3      # pieces of 2, 2 and 1 learners


def test_training_leaves_no_log_folder(tiny_config, tiny_task, tmp_path, monkeypatch):
    # SB3's default logger makes an empty folder SB3-<date> in the temporary directory per learn()
    import tempfile

    from chaos_naf.ours.sb3 import train_learner

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    out = train_learner("TD3", "paper", tiny_config, tiny_task, seed=0, transitions=50, checkpoints=2)
    assert out["checkpoint_steps"].tolist() == [25, 50]
    assert [path.name for path in tmp_path.glob("SB3-*")] == []
