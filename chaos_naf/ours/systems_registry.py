"""Every map the package has, by name: its constructor, the settings the book trains it with, the
units its learner sees, its gymnasium id. The command line (``chaos-naf train --system``) and the
gymnasium registration read this one table.

==================  ==============================================  =========  =============================
name                plant                                           units      gymnasium id
==================  ==============================================  =========  =============================
``gumowski-mira``   :class:`~chaos_naf.paper.systems.GumowskiMira`   own        ``chaos_naf/GumowskiMira-v0``
``henon``           :class:`~chaos_naf.ours.maps.Henon`              D          ``chaos_naf/Henon-v0``
``logistic``        :class:`~chaos_naf.ours.maps.Logistic`           D          ``chaos_naf/Logistic-v0``
``rossler``         :class:`~chaos_naf.ours.flows.RosslerReturnMap`  own        ``chaos_naf/RosslerReturnMap-v0``
``dysts:NAME``      :class:`~chaos_naf.ours.catalogue.DystsMap`      D          ``chaos_naf/DystsNAME-v0``
==================  ==============================================  =========  =============================

``dysts:NAME`` is any map of the `dysts` catalogue (:data:`~chaos_naf.ours.catalogue.MAP_NAMES`,
chapter 13), resolved by :func:`resolve` and kept out of :data:`SYSTEMS`, which lists the package's
own maps. Its settings are those of a new map: chapter 8's schedule and units, with the start box,
the half-width of D and ``eps`` from the map's uncontrolled orbit
(:func:`~chaos_naf.ours.catalogue.map_settings`), computed when first asked for.

The settings are the book's: the paper's for Gumowski–Mira (chapters 1–6 and 14), chapter 8's ``MAPS``,
``OBSERVE``, ``COMMON`` and ``PROBES`` for Hénon and the logistic map, chapter 9's ``COMMON`` for
the Rössler return map. They are given in the plant's own units.

Units ``D`` (chapter 8): the plant is observed in its own units to estimate ``x_hat_f`` (Sec. II),
then the learner sees it through :class:`~chaos_naf.ours.maps.Rescaled`, ``z = (x - x_hat_f) / h``
with ``h`` the half-width of D, so that D is the paper's box ``||z||_inf <= 1``; the start box,
``eps`` and the half-width are converted to match. Chapter 8 shows that the NAF learns Hénon and
the logistic map only so (no learner of the paper's method holds either map in its own units).

Importing this module is light (numpy only); the maps are imported when first built, and dysts
when a ``dysts:NAME`` entry's settings are first read.
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

from ..paper.config import AlgorithmConfig

if TYPE_CHECKING:
    from ..paper.env import ControlledMapEnv
    from ..paper.region import RegionEstimate
    from ..paper.systems import ControlledMap
    from ..paper.task import Task
    from .maps import Rescaled
    from .methods import Config

__all__ = ["SystemSpec", "SYSTEMS", "UNITS", "DYSTS_PREFIX", "MAX_KEPT_STATES", "ORBIT_ENVS", "resolve", "default_config",
           "build_task", "rescaled_task_parts", "estimate_region", "system_from_record", "spec_for_record",
           "make_env", "register_envs"]

#: The units a learner may see its plant in (see the module's docstring).
UNITS = ("own", "D")

#: Chapter 8's amount of uncontrolled data and schedule for both of its maps (``OBSERVE``, ``COMMON``).
_CHAPTER_8 = dict(observe_initial=500, observe_steps=500, behaviours=8, steps_per_behaviour=1500,
                  update_interval=15)


@dataclass(frozen=True)
class SystemSpec:
    """One map: how to build it, the settings its runs use, its units and its gymnasium id."""

    name: str                       #: the command line's name (``--system``)
    label: str                      #: for people
    system_name: str                #: the plant's own ``ControlledMap.name`` (in summary.json)
    module: str                     #: where its class lives (imported on first use)
    class_name: str
    env_id: str
    settings: Mapping = field(default_factory=dict)         #: Config fields of every method, plant units
    method_settings: Mapping = field(default_factory=dict)  #: method name -> further Config fields
    units: str = "own"              #: the units the book's learners see it in
    chapter: str = ""
    description: str = ""

    def plant_class(self) -> type[ControlledMap]:
        import importlib

        return getattr(importlib.import_module(self.module), self.class_name)

    def build(self, config: AlgorithmConfig | None = None) -> ControlledMap:
        """The plant with the book's parameters (Gumowski–Mira: ``config.b`` and ``config.eta``; a
        ``dysts:NAME`` map: its dysts parameters and the input gain of a new map)."""
        cls = self.plant_class()
        if self.name.startswith(DYSTS_PREFIX):
            return cls(self.name[len(DYSTS_PREFIX):])
        if self.name == "gumowski-mira":
            config = AlgorithmConfig() if config is None else config
            return cls(b=config.b, eta=config.eta)
        return cls()

    @property
    def steps_per_behaviour(self) -> int:
        """K of this map's runs: the length of its gymnasium episodes."""
        return int(self.settings.get("steps_per_behaviour", AlgorithmConfig.steps_per_behaviour))


SYSTEMS: "OrderedDict[str, SystemSpec]" = OrderedDict((spec.name, spec) for spec in (
    SystemSpec("gumowski-mira", "Gumowski–Mira", "gumowski-mira", "chaos_naf.paper.systems", "GumowskiMira",
               "chaos_naf/GumowskiMira-v0", {}, {}, "own", "1-6",
               "the paper's map (Eq. 15-17), b=0.008, eta=-0.8; the paper's settings"),
    SystemSpec("henon", "Hénon", "henon", "chaos_naf.ours.maps", "Henon", "chaos_naf/Henon-v0",
               dict(init_low=(-0.3, -0.1), init_high=(0.3, 0.1), region_half_width=0.2, **_CHAPTER_8),
               {"bias-removal": dict(probe_steps=1000)}, "D", "8",
               "Henon map a=1.4, b=0.3, gain 0.04; chapter 8: D of half-width 0.2, M=8, K=1500, k_p=15"),
    SystemSpec("logistic", "logistic", "logistic", "chaos_naf.ours.maps", "Logistic", "chaos_naf/Logistic-v0",
               dict(init_low=(0.1,), init_high=(0.9,), region_half_width=0.05, **_CHAPTER_8),
               {"bias-removal": dict(probe_steps=1000)}, "D", "8",
               "logistic map r=3.9, gain 0.02; chapter 8: D of half-width 0.05, M=8, K=1500, k_p=15"),
    SystemSpec("rossler", "Rössler return map", "rossler-return-map", "chaos_naf.ours.flows", "RosslerReturnMap",
               "chaos_naf/RosslerReturnMap-v0",
               dict(eps=0.05, observe_initial=200, observe_steps=40, init_low=(-9.0, 0.0), init_high=(-3.0, 0.05),
                    start_burn_in=5, region_half_width=0.5, steps_per_behaviour=150, behaviours=12,
                    update_interval=1, updates_per_round=1, eval_starts=2, final_eval_starts=8,
                    learning_starts=32),
               {"bias-removal": dict(probe_steps=30, retrain_attempts=0)}, "own", "9",
               "Rossler flow a=b=0.2, c=5.7 through its Poincare map (y=0); chapter 9: M=12, K=150 returns"),
))


#: The prefix of the names of the dysts catalogue's maps (``dysts:Henon``).
DYSTS_PREFIX = "dysts:"


class _MapSettings(Mapping):
    """The settings of a new map ``dysts:NAME``, computed from its uncontrolled orbit when first read."""

    def __init__(self, map_name: str):
        self.map_name = map_name
        self._values: dict | None = None

    def _settings(self) -> dict:
        if self._values is None:
            from .catalogue import map_settings

            found = map_settings(self.map_name)
            self._values = dict(init_low=found["init_low"], init_high=found["init_high"],
                                region_half_width=found["region_half_width"], eps=found["eps"], **_CHAPTER_8)
        return self._values

    def __getitem__(self, key):
        return self._settings()[key]

    def __iter__(self):
        return iter(self._settings())

    def __len__(self) -> int:
        return len(self._settings())


_DYSTS_SPECS: dict[str, SystemSpec] = {}


def _dysts_spec(name: str) -> SystemSpec:
    """The entry of ``dysts:NAME`` (one object per name, built on first use)."""
    from .catalogue import MAP_NAMES

    map_name = name[len(DYSTS_PREFIX):]
    if map_name not in MAP_NAMES:
        raise ValueError(f"unknown dysts map {map_name!r}; expected one of {', '.join(MAP_NAMES)}")
    if name not in _DYSTS_SPECS:
        _DYSTS_SPECS[name] = SystemSpec(
            name, f"{map_name} (dysts)", name, "chaos_naf.ours.catalogue", "DystsMap", f"chaos_naf/Dysts{map_name}-v0",
            _MapSettings(map_name), {"bias-removal": dict(probe_steps=1000)}, "D", "13",
            f"dysts' {map_name} map, its published parameters; the settings of a new map (chapter 13)")
    return _DYSTS_SPECS[name]


def resolve(name: str) -> SystemSpec:
    """The entry of ``name``: a command-line name (``rossler``, ``dysts:Henon``) or a plant's own
    name (``rossler-return-map``)."""
    if name in SYSTEMS:
        return SYSTEMS[name]
    for spec in SYSTEMS.values():
        if spec.system_name == name:
            return spec
    if isinstance(name, str) and name.startswith(DYSTS_PREFIX):
        return _dysts_spec(name)
    raise ValueError(f"unknown system {name!r}; expected one of {', '.join(SYSTEMS)} or {DYSTS_PREFIX}NAME "
                     f"(a map of dysts.maps)")


def default_config(name: str, method: str = "paper", **overrides: Any) -> Config:
    """The :class:`~chaos_naf.ours.methods.Config` of a run of ``method`` on map ``name``, in the
    plant's own units: the method's settings, then the map's (the book's), then ``overrides``."""
    from .methods import Config

    spec = resolve(name)
    return Config.for_method(method, **{**spec.settings, **spec.method_settings.get(method, {}), **overrides})


def build_task(name: str, config: AlgorithmConfig, units: str | None = None) -> tuple[AlgorithmConfig, Task]:
    """The plant ``name`` and the task a learner of ``config`` (plant units) trains on.

    Returns ``(learner_config, task)``: with units ``own`` the config itself and
    ``make_task(config, system=plant)``; with units ``D`` (default: the map's) the config in the
    rescaled units and the task of the :class:`~chaos_naf.ours.maps.Rescaled` plant (see the module)."""
    from ..paper.task import make_task

    spec = resolve(name)
    units = spec.units if units is None else units
    if units not in UNITS:
        raise ValueError(f"units must be one of {', '.join(UNITS)}; got {units!r}")
    plant = spec.build(config)
    if units == "own":
        return config, make_task(config, system=plant)
    learner_config, scaled, _ = rescaled_task_parts(plant, config)
    return learner_config, make_task(learner_config, system=scaled)


#: At most this many states kept by Eq. (2) are clustered (single linkage needs their pairwise distances).
MAX_KEPT_STATES = 20000


def estimate_region(plant: ControlledMap, config: AlgorithmConfig) -> RegionEstimate:
    """Sec. II's estimate of ``plant``'s fixed points with ``config``'s settings
    (:func:`~chaos_naf.paper.region.estimate_fixed_points`). Raises ValueError where no state
    satisfies Eq. (2), or more than :data:`MAX_KEPT_STATES` do (``eps`` too large for the map)."""
    from ..paper.region import estimate_fixed_points

    return estimate_fixed_points(plant, n_initial=config.observe_initial, n_steps=config.observe_steps,
                                 eps=config.eps, p=config.p, seed=config.region_seed, init_low=config.init_low,
                                 init_high=config.init_high, max_kept=MAX_KEPT_STATES)


def rescaled_task_parts(plant: ControlledMap, config: AlgorithmConfig,
                        estimate: RegionEstimate | None = None) -> tuple[AlgorithmConfig, Rescaled, RegionEstimate]:
    """What a learner of ``config`` (plant units) sees of ``plant`` in units of D: ``(learner_config,
    rescaled plant, Sec. II's estimate)``; ``estimate`` (:func:`estimate_region`'s) is computed where
    not given. Raises ValueError where Sec. II finds no fixed point (:func:`estimate_region`)."""
    from .maps import Rescaled

    estimate = estimate_region(plant, config) if estimate is None else estimate
    half_width = float(config.region_half_width)
    scaled = Rescaled(plant, estimate.fixed_point, half_width)
    learner_config = config.replace(init_low=tuple(scaled.from_plant(config.init_low).tolist()),
                                    init_high=tuple(scaled.from_plant(config.init_high).tolist()),
                                    region_half_width=1.0, eps=config.eps / half_width)
    return learner_config, scaled, estimate


def spec_for_record(record: Mapping) -> tuple[SystemSpec, str]:
    """The entry and the units of a system record ``{"name", "parameters"}`` (summary.json)."""
    name = str(record.get("name"))
    if name.endswith("-rescaled"):
        return resolve(name[: -len("-rescaled")]), "D"
    return resolve(name), "own"


def system_from_record(record: Mapping) -> ControlledMap:
    """Rebuild the plant a run trained on from its record ``{"name": ..., "parameters": {...}}``
    (``summary.json["system"]``, a controller file's ``metadata["system"]``)."""
    if not isinstance(record, Mapping):
        raise ValueError(f"a system record must be an object with name and parameters; got {record!r}")
    spec, units = spec_for_record(record)
    parameters = dict(record.get("parameters") or {})
    cls = spec.plant_class()
    if units == "own":
        parameters.pop("section", None)  # a description (the Rössler section), not an argument
        return cls(**parameters)
    from .maps import Rescaled

    expected = f"{cls.__module__}.{cls.__qualname__}"
    if parameters.get("plant", expected) != expected:
        raise ValueError(f"the record's plant is {parameters.get('plant')!r}, not {expected!r}")
    plant_parameters = {key[len("plant_"):]: value for key, value in parameters.items() if key.startswith("plant_")}
    plant_parameters.pop("section", None)
    if "center" not in parameters or "scale" not in parameters:
        raise ValueError("a rescaled system's record needs its center and scale")
    return Rescaled(cls(**plant_parameters), np.asarray(parameters["center"], dtype=float), parameters["scale"])


# ------------------------------------------------------------------------------------ gymnasium
def make_env(system: str = "gumowski-mira", config: AlgorithmConfig | None = None, task: Task | None = None,
             units: str | None = None, **kwargs: Any) -> ControlledMapEnv:
    """The gymnasium environment of map ``system`` (the entry point of its registered id).

    Without ``task`` the task is built as ``chaos-naf train --system`` builds it, from ``config``
    (plant units; default: the map's paper-method config) and ``units`` (default: the map's), once
    per process; the learner's config then drives the environment (K, the start box). With
    ``task``, ``config`` is the learner's config as given. Other arguments go to
    :class:`~chaos_naf.paper.env.ControlledMapEnv`."""
    from ..paper.env import ControlledMapEnv, task_once

    if task is None:
        config = default_config(system) if config is None else config
        name, units = resolve(system).name, resolve(system).units if units is None else units
        config, task = task_once(("build_task", name, units, config.fingerprint()),
                                 lambda: build_task(name, config, units))
    elif config is None:
        if (resolve(system).units if units is None else units) != "own":
            raise ValueError(f"with a task of {system!r} in units of D, pass the learner's config too "
                             "(the first element of build_task's result)")
        config = default_config(system)
    return ControlledMapEnv(config, task, **kwargs)


#: The periodic orbits the book trains (chapter 10), by (system, period): their gymnasium ids
#: (:func:`chaos_naf.ours.periodic.make_orbit_env`; ``max_episode_steps`` = the map's K).
ORBIT_ENVS = {("henon", 2): "chaos_naf/Henon-P2-v0", ("logistic", 2): "chaos_naf/Logistic-P2-v0",
              ("logistic", 3): "chaos_naf/Logistic-P3-v0"}


def register_envs() -> None:
    """Register every map's gymnasium id with ``max_episode_steps`` = K of its runs (a second call
    does nothing). The Gumowski–Mira id is the paper's own environment class."""
    import gymnasium

    for spec in SYSTEMS.values():
        if spec.env_id in gymnasium.registry:
            continue
        if spec.name == "gumowski-mira":
            gymnasium.register(id=spec.env_id, entry_point="chaos_naf.paper.env:GumowskiMiraEnv",
                               max_episode_steps=spec.steps_per_behaviour)
        else:
            gymnasium.register(id=spec.env_id, entry_point="chaos_naf.ours.systems_registry:make_env",
                               kwargs={"system": spec.name}, max_episode_steps=spec.steps_per_behaviour)
    for (name, period), env_id in ORBIT_ENVS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point="chaos_naf.ours.periodic:make_orbit_env",
                               kwargs={"system": name, "period": period},
                               max_episode_steps=SYSTEMS[name].steps_per_behaviour)
