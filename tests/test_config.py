"""The configuration: the paper's table as defaults (chaos_naf.paper.config.AlgorithmConfig), the
methods and our settings on top (chaos_naf.ours.methods.Config), documented fields, validation,
round trips."""
from __future__ import annotations

import ast
import dataclasses
import inspect
import json

import numpy as np
import pytest

import chaos_naf
import chaos_naf.ours.methods as methods_module
import chaos_naf.paper.config as algorithm_config_module
from chaos_naf.ours.methods import METHOD_SETTINGS, METHODS, Config, Method
from chaos_naf.paper.algorithm import TrainingResult
from chaos_naf.paper.config import AlgorithmConfig, ConfigError


def _field_docs(module, class_name) -> dict:
    """Field name -> the docstring that follows it in the class body of ``module`` (None if none)."""
    tree = ast.parse(inspect.getsource(module))
    cls = next(node for node in tree.body if isinstance(node, ast.ClassDef) and node.name == class_name)
    docs = {}
    body = cls.body
    for i, node in enumerate(body):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            following = body[i + 1] if i + 1 < len(body) else None
            ok = (isinstance(following, ast.Expr) and isinstance(following.value, ast.Constant)
                  and isinstance(following.value.value, str) and following.value.value.strip())
            docs[node.target.id] = following.value.value if ok else None
    return docs


def _all_field_docs() -> dict:
    return {**_field_docs(algorithm_config_module, "AlgorithmConfig"), **_field_docs(methods_module, "Config")}


def test_defaults_are_the_papers_table():
    c = Config()
    paper = dict(buffer_size=1_000_000, batch_size=64, learning_rate=1.25e-3, beta=0.01, gamma=0.99,
                 m1=0.08, m2=0.18, q=20.0, steps_per_behaviour=10800, updates_per_round=2,
                 update_interval=80, hidden=(32, 32, 32), mu_scale=2.0, eps=0.02, p=1,
                 region_half_width=1.0, b=0.008, eta=-0.8, method="paper", td_target_clip=None)
    for name, value in paper.items():
        assert getattr(c, name) == value, name


def test_every_field_has_a_docstring_in_the_source():
    documented = _all_field_docs()
    fields = {f.name for f in dataclasses.fields(Config)}
    assert set(documented) == fields
    missing = sorted(name for name, doc in documented.items() if doc is None)
    assert not missing, f"fields without a docstring: {missing}"


def test_algorithm_1_reads_only_its_own_fields():
    """The paper's configuration holds Algorithm 1's settings; the methods' settings are ours."""
    algorithm = {f.name for f in dataclasses.fields(AlgorithmConfig)}
    ours = {f.name for f in dataclasses.fields(Config)} - algorithm
    assert {"method", "restart_checks", "probe_offsets", "probe_spacings", "self_check_runs",
            "retrain_attempts", "probe_steps"} <= ours
    assert set(_field_docs(algorithm_config_module, "AlgorithmConfig")) == algorithm
    assert set(_field_docs(methods_module, "Config")) == ours
    assert issubclass(Config, AlgorithmConfig) and chaos_naf.Config is Config
    assert chaos_naf.AlgorithmConfig is AlgorithmConfig
    with pytest.raises(ValueError, match="unknown Config fields: method"):
        AlgorithmConfig().replace(method="paper")


def test_fields_not_in_the_paper_say_so():
    """Every default that is not the paper's carries "Not in the paper" in its docstring, and every
    setting of our methods names the method it belongs to."""
    docs = _all_field_docs()
    for name in ("observe_initial", "observe_steps", "region_seed", "behaviours", "learning_starts",
                 "ou_theta", "ou_sigma", "init_low", "start_burn_in", "td_target_clip", "eval_starts",
                 "final_eval_starts", "eval_grid"):
        assert "not in the paper" in docs[name].lower(), name
    ours = set(_field_docs(methods_module, "Config")) - {"method"}
    assert ours
    for name in ours:
        assert "bias-removal" in docs[name], name


BAD_VALUES = [
    ("observe_initial", 0), ("observe_steps", -1), ("buffer_size", 0), ("batch_size", 0),
    ("batch_size", 64.0), ("steps_per_behaviour", 0), ("updates_per_round", 0), ("update_interval", 0),
    ("behaviours", 0), ("eval_starts", 0), ("final_eval_starts", 0), ("eval_grid", 0), ("probe_steps", 0),
    ("behaviours", True), ("eps", 0.0), ("eps", -0.02), ("eps", np.nan), ("region_half_width", 0.0),
    ("m1", 0.0), ("m2", -0.18), ("q", 0.0), ("q", np.inf), ("learning_rate", 0.0), ("mu_scale", 0.0),
    ("p", 3), ("p", 0), ("beta", 0.0), ("beta", 1.5), ("ou_theta", 0.0), ("ou_theta", 2.0),
    ("gamma", 1.0), ("gamma", -0.1), ("ou_sigma", -0.2), ("ou_sigma", np.nan), ("method", "magic"),
    ("learning_starts", 0), ("learning_starts", 1.5),
]


@pytest.mark.parametrize("name, value", BAD_VALUES)
def test_bad_values_raise_naming_the_field(name, value):
    with pytest.raises(ValueError, match=name):
        Config(**{name: value})
    with pytest.raises(ValueError, match=name):
        Config().replace(**{name: value})


def test_all_problems_are_reported_at_once():
    with pytest.raises(ValueError) as info:
        Config(batch_size=0, gamma=1.0)
    assert "batch_size" in str(info.value) and "gamma" in str(info.value)


@pytest.mark.parametrize("p", [1, 2, np.inf, float("inf")])
def test_good_norms_accepted(p):
    assert Config(p=p).p == p


def test_replace_checks_unknown_fields():
    c = Config()
    assert c.replace(batch_size=32).batch_size == 32 and c.batch_size == 64
    with pytest.raises(ValueError, match="unknown Config fields: bogus"):
        c.replace(bogus=1)


def test_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        Config().batch_size = 3


@pytest.mark.parametrize("changes", [{}, {"p": np.inf}, {"p": 2, "td_target_clip": 0.0, "method": "bias-removal"},
                                     {"hidden": (16, 8), "init_low": (-2.0, -1.0), "probe_offsets": (0.1,)}])
def test_dict_round_trip_including_json(changes):
    c = Config(**changes)
    assert Config.from_dict(c.to_dict()) == c
    text = json.dumps(c.to_dict())  # p = inf must be JSON-safe
    assert "Infinity" not in text
    back = Config.from_dict(json.loads(text))
    assert back == c
    assert back.fingerprint() == c.fingerprint()
    assert isinstance(back.hidden, tuple) and isinstance(back.init_low, tuple)


def test_to_dict_writes_inf_as_text():
    assert Config(p=np.inf).to_dict()["p"] == "inf"
    assert Config().to_dict()["p"] == 1


def test_from_dict_names_unknown_keys_like_replace_and_validates():
    data = Config().to_dict()
    data["something_new"] = 3
    with pytest.raises(ValueError, match="unknown Config fields: something_new"):
        Config.from_dict(data)
    del data["something_new"]
    assert Config.from_dict(data) == Config()
    data["gamma"] = 2.0
    with pytest.raises(ValueError, match="gamma"):
        Config.from_dict(data)


def test_fingerprint_distinguishes_configs():
    assert Config().fingerprint() == Config().fingerprint()
    assert Config().fingerprint() != Config(gamma=0.98).fingerprint()


def test_methods_listed():
    assert list(METHODS) == ["paper", "bias-removal"]
    for name, method in METHODS.items():
        assert isinstance(method, Method) and method.name == name
        assert isinstance(method.description, str) and method.description
        assert callable(method.run) and issubclass(method.result_type, TrainingResult)
        assert METHOD_SETTINGS[name] == dict(method.settings)
        config = Config.for_method(name)
        assert config.method == name
        for key, value in method.settings.items():
            assert getattr(config, key) == value, (name, key)
    assert METHODS["paper"].settings == {} and METHODS["paper"].result_type is TrainingResult
    from chaos_naf.paper.algorithm import train as algorithm_1

    assert METHODS["paper"].stage is algorithm_1 and METHODS["paper"].finish is None
    assert METHODS["paper"].calibrate is None and METHODS["paper"].check is None
    from chaos_naf.ours.bias_removal import find_bias, finish_training, first_stage, self_check

    assert METHODS["bias-removal"].stage is first_stage and METHODS["bias-removal"].finish is finish_training
    assert METHODS["bias-removal"].calibrate is find_bias and METHODS["bias-removal"].check is self_check


def test_for_method_applies_overrides_after_the_settings():
    config = Config.for_method("bias-removal", behaviours=7, ou_sigma=0.3)
    assert (config.behaviours, config.ou_sigma, config.td_target_clip) == (7, 0.3, 0.0)
    with pytest.raises(ValueError, match="method must be one of paper, bias-removal; got 'nope'"):
        Config.for_method("nope")


def test_train_needs_a_config_of_the_methods():
    with pytest.raises(ValueError, match="chaos_naf.Config"):
        chaos_naf.train(AlgorithmConfig(), [0])


@pytest.mark.parametrize("changes, name", [
    ({"start_burn_in": -1}, "start_burn_in"),
    ({"init_low": (1.0, -3.0), "init_high": (0.0, 3.0)}, "init_low"),
    ({"init_low": (-3.0,), "init_high": (3.0, 3.0)}, "init_low"),
    ({"init_low": (float("nan"), -3.0)}, "init_low"),
    ({"td_target_clip": float("nan")}, "td_target_clip"),
    ({"td_target_clip": "0"}, "td_target_clip"),
])
def test_more_bad_values_are_named(changes, name):
    with pytest.raises(ValueError, match=name):
        Config(**changes)


def test_algorithm_config_reads_a_methods_dict_and_ignores_the_methods_fields():
    config = Config.for_method("bias-removal", p=np.inf)
    algorithm = AlgorithmConfig.from_dict(json.loads(json.dumps(config.to_dict())))
    assert type(algorithm) is AlgorithmConfig
    for f in dataclasses.fields(AlgorithmConfig):
        assert getattr(algorithm, f.name) == getattr(config, f.name), f.name


# ------------------------------------------------------------------------------------------ device
def _torch_sees(monkeypatch, gpus: int) -> None:
    """Make torch report ``gpus`` CUDA GPUs (0: none), as a machine with that many would."""
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: gpus > 0)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: gpus)


@pytest.mark.parametrize("device", ["cuda", "cuda:0", "cuda:1"])
def test_a_cuda_device_this_machine_lacks_is_one_line_naming_it(device, monkeypatch):
    _torch_sees(monkeypatch, 0)
    for build in (lambda: Config(device=device), lambda: Config().replace(device=device),
                  lambda: AlgorithmConfig(device=device), lambda: Config.from_dict({"device": device})):
        with pytest.raises(ConfigError, match=f"device must be 'cpu' on this machine .*got '{device}'$") \
                as info:
            build()
        assert "\n" not in str(info.value)


def test_a_cuda_device_torch_sees_is_accepted_and_resolved(monkeypatch):
    import torch

    from chaos_naf.base.validation import resolve_device

    _torch_sees(monkeypatch, 2)
    for device in ("cuda", "cuda:0", "cuda:1"):
        assert Config(device=device).device == device
        assert resolve_device(device) == torch.device(device)
    with pytest.raises(ConfigError, match=r"one of cuda:0\.\.cuda:1 \(torch sees 2 CUDA GPU\(s\) here\); "
                                                    r"got 'cuda:2'"):
        Config(device="cuda:2")


@pytest.mark.parametrize("device, message", [
    ("cpu:3", "'cpu' (or 'cpu:0') for the CPU; got 'cpu:3'"), ("mps", "'cpu' or 'cuda'; got 'mps'"),
    ("meta", "'cpu' or 'cuda'; got 'meta'"), ("tpu", "'cpu' or 'cuda'; got 'tpu'"),
    ("", "'cpu' or 'cuda'; got ''"), (3, "'cpu' or 'cuda'; got 3"),
])
def test_devices_the_learners_cannot_use_are_refused(device, message, monkeypatch):
    _torch_sees(monkeypatch, 1)
    with pytest.raises(ConfigError, match="^device must be ") as info:
        Config(device=device)
    assert str(info.value).endswith(message), str(info.value)


def test_the_cpu_needs_no_gpu_and_one_function_resolves_the_device(monkeypatch):
    import torch

    from chaos_naf.base import validation
    from chaos_naf.paper import algorithm, network

    _torch_sees(monkeypatch, 0)
    assert Config(device="cpu").device == "cpu" and Config(device="cpu:0").device == "cpu:0"
    assert validation.resolve_device("cpu") == torch.device("cpu")
    assert validation.resolve_device(torch.device("cpu")) == torch.device("cpu")
    # the configuration, the networks and the thread setting resolve the device with one function
    assert (algorithm_config_module.resolve_device is network.resolve_device is algorithm.resolve_device
            is validation.resolve_device)
    with pytest.raises(ValueError, match="device must be 'cpu' on this machine"):
        network.NAFEnsemble([np.random.default_rng(0)], 2, 1, (4,), device="cuda")
