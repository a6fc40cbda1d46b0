"""Tuner configuration: frozen dataclasses that round-trip through TOML.

A config file has top-level keys (``seed``, ``steps``, ``checkpoint_every``, ``objective_kind``)
and one table per section, ``[robot]``, ``[road]``, ``[targets]``, ``[weights]``,
``[scenarios]``, ``[objective]``, ``[vehicle]``, ``[optimizer]``;
every key is optional and defaults to the embedded default below. Unknown keys and bad values
raise :class:`ConfigError` naming the key (``scenarios.count``), before anything runs.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = [
    "VehicleConfig",
    "RobotConfig",
    "RoadConfig",
    "TargetsConfig",
    "DEFAULT_SURFACES",
    "initial_weights",
    "ConfigError",
    "WeightsConfig",
    "ScenarioConfig",
    "ObjectiveConfig",
    "OptimizerConfig",
    "TunerConfig",
    "load_config",
    "config_from_dict",
    "config_to_dict",
    "dumps_toml",
]


class ConfigError(ValueError):
    """A bad tuner configuration; the message names the offending key."""


@dataclass(frozen=True)
class WeightsConfig:
    """What is tuned and from where.

    init: starting weights, ``"fig4"`` or ``"fig5"`` (the paper's, D7), ``"vehicle"``
    (:func:`jglocal.params.vehicle_weights`) or ``"auto"`` (fig5 for the section5 objective,
    vehicle for the vehicle objective);
    sharing: ``"paper"`` (odd and even wheels share Q and R, as in Sec. V) or ``"per_wheel"``;
    q_form: ``"diag"`` (log-diagonal Q) or ``"cholesky"`` (full Q = L L^T, log-diagonal L).
    """

    init: str = "auto"
    sharing: str = "paper"
    q_form: str = "diag"


#: The default training and held-out surfaces: dry concrete to ice (docs/design.md#D12).
DEFAULT_SURFACES = ("dry_concrete", "dry_asphalt", "wet_asphalt", "wet_cobblestone", "snow", "ice")


def _robot_as_robot(self):
    """As a :class:`jglocal.params.Robot`."""
    from jglocal.params import Robot

    return Robot(**{f.name: getattr(self, f.name) for f in dataclasses.fields(self)})


def _robot_config_class():
    """``RobotConfig``: the fields and defaults of :class:`jglocal.params.Robot` (one list of
    robot keys, the library's), as a frozen dataclass section."""
    from jglocal.params import Robot

    fields = [(name, type(default), field(default=default))
              for name, default in Robot._field_defaults.items()]
    doc = """The robot (:class:`jglocal.params.Robot`; SI units). Every key is optional; the
    defaults are the default plant and vehicle (docs/design.md#D8, D14), a 50 kg platform.

    mass (kg); yaw_inertia (kg m^2; when not given, a uniform plate over the wheel contact
    points of the given mass and size, ``m ((2 l_x)^2 + (2 l_y)^2) / 12``); wheel_radius (m);
    wheel_inertia (kg m^2); half_length, half_width (m: wheels at +-half_length,
    +-half_width); cg_height (m, 0: no load transfer); roller_angle (rad); tire_lag
    ``[tau_x, tau_y]`` (s); wheel_speed (rad/s, the design operating point); torque_limit
    (N m per wheel).
    """
    return dataclasses.make_dataclass("RobotConfig", fields, frozen=True,
                                      namespace={"robot": _robot_as_robot, "__doc__": doc,
                                                 "__module__": __name__})


RobotConfig = _robot_config_class()


@dataclass(frozen=True)
class RoadConfig:
    """The road. surface, slip: the design's nominal surface and operating slip (the design
    plant is the tangent of that surface's curve there, D12); surfaces: the surfaces the
    training and held-out scenarios are drawn from, obeyed exactly (named scenarios too: a
    split-friction scenario needs both of its surfaces listed); named: names of further named
    scenarios to train on although their surfaces are not listed (e.g. ``["split_left_ice"]``).
    """

    surface: str = "dry_concrete"
    slip: float = 0.05
    surfaces: tuple[str, ...] = DEFAULT_SURFACES
    named: tuple[str, ...] = ()


#: The paper's 200 N over the default plant's friction limit on dry concrete (docs/design.md#D7).
PAPER_TARGET_FRACTION = 1.4963415494674543


@dataclass(frozen=True)
class TargetsConfig:
    """The Sec. V references (D7): ``x* = [-+F, F, slip, 0]`` per wheel. ``F`` is ``force_N``
    when > 0, else ``fraction`` times the robot's friction limit on ``road.surface`` (static
    load times peak friction); the default fraction, 1.496, is the paper's 200 N on the default
    plant (200 / (122.6 N x 1.090)), so every robot gets the paper's relative demand."""

    fraction: float = PAPER_TARGET_FRACTION
    force_N: float = 0.0
    slip: float = 1.0


@dataclass(frozen=True)
class ScenarioConfig:
    """The friction scenario distribution (see :mod:`tuning.scenarios`).

    count: training scenarios (a multiple of the device count when sharded);
    heldout: held-out evaluation scenarios, drawn with ``seed + heldout_seed_offset``;
    load_transfer: largest longitudinal/lateral load-transfer fraction (+/-);
    slip_fraction: range of the operating slip as a fraction of each surface's peak slip;
    tau_scale: range of the relaxation-time multiplier;
    named_fraction: share of training scenarios replaced by the named ones (uniform
    surfaces, split friction, one wheel on ice; only those on ``road.surfaces``), so they are
    always covered. The surfaces themselves are ``[road] surfaces``.
    """

    count: int = 32
    heldout: int = 256
    heldout_seed_offset: int = 1000
    load_transfer: float = 0.2
    slip_fraction: tuple[float, float] = (0.2, 0.8)
    tau_scale: tuple[float, float] = (0.8, 1.25)
    named_fraction: float = 0.25


@dataclass(frozen=True)
class ObjectiveConfig:
    """Soft goals (weighted surrogates, each normalized by its scale) and hard goals
    (penalties), aggregated over scenarios, in the spirit of ``systune``.

    rise/overshoot/settling/torque weights and scales: soft goals on the Sec. V responses of
    F_x and F_y of all wheels; ``torque`` is a soft peak |T| (N m);
    overshoot_cap_pct, margin: hard goals, overshoot <= cap and spectral abscissa <= -margin
    (rad/s), each ``penalty_weight * softplus(violation / scale)``; ``penalty_weight`` also
    weighs the hard requirements' exact penalty;
    guard_margin: the no-regret guards in training are the initial values tightened by this
    fraction (0: exactly "no worse"; a margin leaves room for the surrogates' error);
    aggregate: ``"mean"``, ``"worst"`` (soft max with ``worst_temperature``) or ``"cvar"`` (mean
    of the worst ``1 - cvar_alpha`` fraction);
    temperature: surrogate temperature (normalized response units, D9);
    requirement_temperature: the (sharper) surrogate temperature the requirements are read at
    in training (0.05 halves an overshoot of a few percent; 0.005 tracks the exact metric);
    settling_temperature: the settling surrogate's own temperature, well below the 2 % band
    (at 0.05 the settling surrogate saturates at the end of the record: no gradient);
    grid: ``"coarse"`` (430 samples, the default), ``"quick"`` (860) or ``"default"`` (2900)
    time grid of :mod:`jglocal.regulation` for the surrogates; evaluation always uses exact
    metrics on the default grid.
    """

    rise_weight: float = 1.0
    rise_scale_ms: float = 1.0
    overshoot_weight: float = 1.0
    overshoot_scale_pct: float = 10.0
    settling_weight: float = 0.2
    settling_scale_ms: float = 10.0
    torque_weight: float = 0.0
    torque_scale: float = 100.0
    overshoot_cap_pct: float = 100.0
    margin: float = 10.0
    penalty_weight: float = 10.0
    guard_margin: float = 0.0
    aggregate: str = "mean"
    cvar_alpha: float = 0.8
    worst_temperature: float = 0.5
    temperature: float = 0.05
    settling_temperature: float = 0.001
    requirement_temperature: float = 0.005
    grid: str = "coarse"


@dataclass(frozen=True)
class ExportConfig:
    """The exported discrete-time lower layer (docs/design.md#D16; ``gains.json``'s
    ``"controller"``, ``--export c|npz``). control_rate_hz: the rate the robot runs the loop at
    (the sampled loop is checked there; the paper's Sec. V gains need 30.7 kHz at a quarter of
    the design wheel speed); wheel_speeds: the schedule's wheel speeds (rad/s, increasing; empty:
    a quarter, half, once and twice ``robot.wheel_speed``)."""

    control_rate_hz: float = 50000.0
    wheel_speeds: tuple[float, ...] = ()


@dataclass(frozen=True)
class VehicleConfig:
    """The closed-loop vehicle objective (``objective_kind = "vehicle"``,
    :mod:`tuning.vehicle_objective`): a maneuver of :mod:`jglocal.trajectory` simulated with
    step ``dt`` (s) on each scenario's road; the controller's friction ``belief`` is the
    scenario's ``"true"`` road, the ``"nominal"`` dry one, or ``"estimated"``: the controller
    runs on the sensors of ``[sensors]`` and learns the road as it drives (docs/design.md#D20),
    and with ``tune_estimator`` the observer's force rate and the friction bank's memory are
    tuned with the weights; ``torque_limit`` (N m).
    Soft terms: RMS path error / ``path_scale_m``, RMS heading error / ``heading_scale_rad``,
    RMS torque / ``torque_scale``, each with its weight; hard term: soft peak of slip over the
    friction peak slip (temperature ``slip_temperature``) above ``slip_limit``, times
    ``slip_weight``. Aggregation over scenarios is ``[objective]``'s."""

    maneuver: str = "diagonal"
    dt: float = 0.002
    belief: str = "true"
    tune_estimator: bool = True
    path_weight: float = 1.0
    path_scale_m: float = 0.01
    heading_weight: float = 0.5
    heading_scale_rad: float = 0.01
    torque_weight: float = 0.1
    torque_scale: float = 1.0
    slip_weight: float = 1.0
    slip_limit: float = 0.8
    slip_temperature: float = 0.05


@dataclass(frozen=True)
class SensorsConfig:
    """What the robot measures, for ``vehicle.belief = "estimated"`` (docs/design.md#D19):
    white-noise standard deviation, constant bias and sample period (s) of the wheel encoders
    (rad/s), the body-velocity sensor (m/s, odometry or optical flow) and the IMU's yaw rate
    (rad/s) and acceleration (m/s^2; noise only). In the closed loop the IMU reports every
    step's mean, so its period is ``vehicle.dt``; the other periods must be whole multiples of
    it. The estimators know the noise levels and subtract the biases (a calibration); a bias
    they do not know is an API matter (:mod:`jglocal.sensors`). The torque sensor is not used
    by the loop (the observer uses the command); it is sampled every step."""

    encoder_noise: float = 0.01
    encoder_bias: float = 0.0
    encoder_period: float = 2e-3
    imu_accel_noise: float = 0.05
    imu_yaw_rate_noise: float = 0.005
    imu_yaw_rate_bias: float = 0.0
    body_velocity_noise: float = 0.02
    body_velocity_bias: float = 0.0
    body_velocity_period: float = 1e-2

    def sensors(self, dt: float):
        """The :class:`jglocal.sensors.Sensors` of this section at loop step ``dt`` (the IMU
        and the torque sensor, unused by the loop, sampled every step)."""
        from jglocal import sensors as sn

        torque = sn.default_sensors().torque
        return sn.Sensors(
            encoder=sn.SensorSpec(self.encoder_noise, self.encoder_bias, self.encoder_period),
            torque=sn.SensorSpec(torque.noise, torque.bias, float(dt)),
            imu_accel=sn.SensorSpec(self.imu_accel_noise, 0.0, float(dt)),
            imu_yaw_rate=sn.SensorSpec(self.imu_yaw_rate_noise, self.imu_yaw_rate_bias,
                                       float(dt)),
            body_velocity=sn.SensorSpec(self.body_velocity_noise, self.body_velocity_bias,
                                        self.body_velocity_period))


@dataclass(frozen=True)
class OptimizerConfig:
    """optax optimizer: ``name`` in adam/adamw/sgd, peak ``learning_rate`` (on log-weights),
    ``schedule`` constant/cosine/warmup_cosine, global-norm ``clip_norm``; early stop after
    ``patience`` steps without a relative improvement of ``min_delta``."""

    name: str = "adam"
    learning_rate: float = 0.1
    schedule: str = "warmup_cosine"
    warmup_steps: int = 10
    clip_norm: float = 1.0
    patience: int = 60
    min_delta: float = 1e-4


@dataclass(frozen=True)
class TunerConfig:
    """Everything a tuning run needs. ``steps``: optimizer steps; ``checkpoint_every``: steps
    between checkpoints; ``objective_kind``: ``"section5"`` (the paper's wheel-level experiment) or
    ``"vehicle"`` (a closed-loop maneuver of the whole vehicle, section ``[vehicle]``)."""

    seed: int = 0
    steps: int = 150
    checkpoint_every: int = 25
    objective_kind: str = "section5"
    robot: RobotConfig = field(default_factory=RobotConfig)
    road: RoadConfig = field(default_factory=RoadConfig)
    targets: TargetsConfig = field(default_factory=TargetsConfig)
    weights: WeightsConfig = field(default_factory=WeightsConfig)
    scenarios: ScenarioConfig = field(default_factory=ScenarioConfig)
    objective: ObjectiveConfig = field(default_factory=ObjectiveConfig)
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    sensors: SensorsConfig = field(default_factory=SensorsConfig)
    export: ExportConfig = field(default_factory=ExportConfig)
    optimizer: OptimizerConfig = field(default_factory=OptimizerConfig)
    #: ``[[requirements]]`` (:class:`tuning.requirements.Requirement`); none: the no-regret
    #: default (no metric ends worse than with the initial weights).
    requirements: tuple = ()
    #: With no requirements: guard every metric with "no worse than the initial weights"
    #: (false: no guard at all, e.g. to trace a trade-off curve).
    no_regret: bool = True
    #: Independent starts of the optimizer (``--starts``): the first from the initial weights,
    #: the others from seeded perturbations of them (log-weights +- ``start_spread``).
    starts: int = 1
    start_spread: float = 1.0

    def replace(self, **changes) -> TunerConfig:
        return dataclasses.replace(self, **changes)


_SECTIONS = {
    "robot": RobotConfig,
    "road": RoadConfig,
    "targets": TargetsConfig,
    "weights": WeightsConfig,
    "scenarios": ScenarioConfig,
    "objective": ObjectiveConfig,
    "vehicle": VehicleConfig,
    "sensors": SensorsConfig,
    "export": ExportConfig,
    "optimizer": OptimizerConfig,
}

_CHOICES = {
    "weights.init": ("auto", "fig4", "fig5", "vehicle"),
    "weights.sharing": ("paper", "per_wheel"),
    "weights.q_form": ("diag", "cholesky"),
    "objective.aggregate": ("mean", "worst", "cvar"),
    "objective.grid": ("coarse", "quick", "default"),
    "optimizer.name": ("adam", "adamw", "sgd"),
    "optimizer.schedule": ("constant", "cosine", "warmup_cosine"),
    "vehicle.maneuver": ("straight", "diagonal", "rotate", "square"),
    "vehicle.belief": ("true", "nominal", "estimated"),
}

_POSITIVE = {
    "steps", "starts", "start_spread", "checkpoint_every", "scenarios.count", "scenarios.heldout",
    "objective.rise_scale_ms", "objective.overshoot_scale_pct", "objective.settling_scale_ms",
    "objective.torque_scale", "objective.temperature", "objective.worst_temperature",
    "objective.settling_temperature", "objective.requirement_temperature",
    "objective.overshoot_cap_pct", "optimizer.learning_rate", "optimizer.clip_norm",
    "optimizer.patience",
    "vehicle.dt", "vehicle.path_scale_m", "vehicle.heading_scale_rad", "vehicle.torque_scale",
    "vehicle.slip_limit", "vehicle.slip_temperature", "targets.fraction", "targets.slip",
    "sensors.encoder_period", "sensors.body_velocity_period",
}
_NON_NEGATIVE = {
    "seed", "scenarios.load_transfer", "scenarios.named_fraction", "scenarios.heldout_seed_offset",
    "objective.rise_weight", "objective.overshoot_weight", "objective.settling_weight",
    "objective.torque_weight", "objective.margin", "objective.penalty_weight",
    "objective.guard_margin",
    "optimizer.warmup_steps", "optimizer.min_delta", "targets.force_N",
    "vehicle.path_weight", "vehicle.heading_weight",
    "vehicle.torque_weight", "vehicle.slip_weight",
    "sensors.encoder_noise", "sensors.imu_accel_noise", "sensors.imu_yaw_rate_noise",
    "sensors.body_velocity_noise",
}


#: List keys of numbers whose length is free (the other number lists have a fixed length).
_NUMBER_LISTS = {"export.wheel_speeds"}


def _coerce(key: str, value: Any, default: Any) -> Any:
    """Check ``value`` against the type of ``default``; return it in that type."""
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{key} must be true or false, got {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key} must be an integer, got {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key} must be a number, got {value!r}")
        if not math.isfinite(float(value)):
            raise ConfigError(f"{key} must be finite, got {value!r}")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"{key} must be a string, got {value!r}")
        return value
    if isinstance(default, tuple):
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key} must be a list, got {value!r}")
        if key in _NUMBER_LISTS:  # any length
            return tuple(_coerce(f"{key}[{k}]", v, 0.0) for k, v in enumerate(value))
        if not default or isinstance(default[0], str):  # a list of names
            if not all(isinstance(v, str) for v in value) or (default and not value):
                what = "a non-empty list" if default else "a list"
                raise ConfigError(f"{key} must be {what} of strings, got {value!r}")
            return tuple(value)
        if len(value) != len(default):
            raise ConfigError(f"{key} must have {len(default)} entries, got {value!r}")
        return tuple(_coerce(f"{key}[{k}]", v, d) for k, (v, d) in
                     enumerate(zip(value, default, strict=True)))
    raise ConfigError(f"{key}: unsupported type")  # pragma: no cover


def _check_values(cfg: TunerConfig) -> None:
    flat = config_to_dict(cfg)

    def get(key):
        node = flat
        for part in key.split("."):
            node = node[part]
        return node

    from tuning import objectives  # the registry knows the objective kinds

    for key, choices in {**_CHOICES, "objective_kind": objectives.names()}.items():
        if get(key) not in choices:
            raise ConfigError(f"{key} must be one of {list(choices)}, got {get(key)!r}")
    for key in _POSITIVE:
        if not get(key) > 0:
            raise ConfigError(f"{key} must be > 0, got {get(key)!r}")
    for key in _NON_NEGATIVE:
        if not get(key) >= 0:
            raise ConfigError(f"{key} must be >= 0, got {get(key)!r}")
    from jglocal import friction  # surface names are the library's

    for name in (cfg.road.surface, *cfg.road.surfaces):
        if name not in friction.SURFACES:
            key = "road.surface" if name == cfg.road.surface else "road.surfaces"
            raise ConfigError(f"{key}: unknown surface {name!r}; known: {list(friction.SURFACES)}")
    named = friction.named_scenarios(1.0)
    for name in cfg.road.named:
        if name not in named:
            raise ConfigError(f"road.named: unknown named scenario {name!r}; known: "
                              f"{sorted(named)}")
    from jglocal.params import check_robot

    try:
        check_robot(cfg.robot.robot())
    except ValueError as err:
        raise ConfigError(str(err)) from None
    if not 0 <= cfg.road.slip < 1:
        raise ConfigError(f"road.slip (the design operating slip) must be in [0, 1), got "
                          f"{cfg.road.slip}")
    lo, hi = cfg.scenarios.slip_fraction
    if not 0 < lo <= hi:
        raise ConfigError(f"scenarios.slip_fraction must satisfy 0 < low <= high, got {[lo, hi]}")
    lo, hi = cfg.scenarios.tau_scale
    if not 0 < lo <= hi:
        raise ConfigError(f"scenarios.tau_scale must satisfy 0 < low <= high, got {[lo, hi]}")
    if not cfg.scenarios.load_transfer < 0.5:
        raise ConfigError("scenarios.load_transfer must be < 0.5 (loads stay positive)")
    if not cfg.scenarios.named_fraction <= 1:
        raise ConfigError("scenarios.named_fraction must be <= 1")
    if cfg.vehicle.belief == "estimated":
        from jglocal import sensors as sn

        try:
            sn.check_sensors(cfg.sensors.sensors(cfg.vehicle.dt), cfg.vehicle.dt)
        except ValueError as err:  # "encoder.period = ...": say it as the config's key
            msg = str(err)
            for name in ("encoder", "imu_accel", "imu_yaw_rate", "body_velocity"):
                for what in ("noise", "bias", "period"):
                    msg = msg.replace(f"{name}.{what}", f"sensors.{name}_{what}")
            raise ConfigError(msg) from None
    from jglocal.export import check_export

    try:
        check_export(cfg.export.control_rate_hz, cfg.export.wheel_speeds)
    except ValueError as err:
        raise ConfigError(str(err)) from None
    if not 0 < cfg.objective.cvar_alpha < 1:
        raise ConfigError(f"objective.cvar_alpha must be in (0, 1), got {cfg.objective.cvar_alpha}")


#: Keys that moved to another section (the message says where).
_MOVED = {"scenarios.surfaces": "road.surfaces", "vehicle.torque_limit": "robot.torque_limit"}


def _did_you_mean(key: str, known) -> str:
    import difflib

    close = difflib.get_close_matches(key, sorted(known), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def config_from_dict(data: dict) -> TunerConfig:
    """Build and validate a config from nested dicts (as parsed from TOML)."""
    if not isinstance(data, dict):
        raise ConfigError("config must be a table")
    base = TunerConfig()
    top = {}
    sections = {}
    requirement_tables = []
    for key, value in data.items():
        if key in _SECTIONS:
            if not isinstance(value, dict):
                raise ConfigError(f"[{key}] must be a table")
            cls = _SECTIONS[key]
            default = cls()
            kwargs = {}
            names = {f.name for f in dataclasses.fields(cls)}
            for sub, sub_value in value.items():
                if f"{key}.{sub}" in _MOVED:
                    raise ConfigError(f"{key}.{sub} is now {_MOVED[f'{key}.{sub}']}")
                if sub not in names:
                    raise ConfigError(f"unknown key {key}.{sub}{_did_you_mean(sub, names)}; "
                                      f"known: {sorted(names)}")
                kwargs[sub] = _coerce(f"{key}.{sub}", sub_value, getattr(default, sub))
            if cls is RobotConfig and "yaw_inertia" not in kwargs:
                from jglocal.params import plate_yaw_inertia

                size = {k: kwargs.get(k, getattr(default, k))
                        for k in ("mass", "half_length", "half_width")}
                if all(isinstance(v, float) and v > 0 for v in size.values()):
                    kwargs["yaw_inertia"] = plate_yaw_inertia(**size)
            sections[key] = cls(**kwargs)
        elif key == "requirements":
            if not isinstance(value, list):
                raise ConfigError("requirements must be an array of tables ([[requirements]])")
            requirement_tables = value
        else:
            names = {f.name for f in dataclasses.fields(TunerConfig)} - set(_SECTIONS)
            if key not in names:
                known = names | set(_SECTIONS)
                raise ConfigError(f"unknown key {key}{_did_you_mean(key, known)}; "
                                  f"known: {sorted(known)}")
            top[key] = _coerce(key, value, getattr(base, key))
    cfg = TunerConfig(**top, **sections)
    if requirement_tables:
        from tuning import objectives
        from tuning.requirements import METRICS, parse_requirements

        if cfg.objective_kind not in objectives.names():
            raise ConfigError(f"objective_kind must be one of {list(objectives.names())}, got "
                              f"{cfg.objective_kind!r}")

        try:
            reqs = parse_requirements(requirement_tables, METRICS.get(cfg.objective_kind, {}))
        except ValueError as err:
            raise ConfigError(str(err)) from None
        cfg = cfg.replace(requirements=reqs)
    _check_values(cfg)
    return cfg


def load_config(path: str | Path) -> TunerConfig:
    """Read and validate a TOML config file."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError as err:
        raise ConfigError(f"config file not found: {path}") from err
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: invalid TOML: {err}") from err
    return config_from_dict(data)


def config_to_dict(cfg: TunerConfig) -> dict:
    """Nested plain dict (tuples become lists), the inverse of :func:`config_from_dict`."""

    def plain(x):
        if isinstance(x, tuple):
            return [plain(v) for v in x]
        return x

    out = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if f.name == "requirements":
            out[f.name] = [r.to_dict() for r in value]
        elif dataclasses.is_dataclass(value):
            out[f.name] = {g.name: plain(getattr(value, g.name)) for g in dataclasses.fields(value)}
        else:
            out[f.name] = plain(value)
    return out


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def dumps_toml(cfg: TunerConfig) -> str:
    """The config as TOML text; ``config_from_dict(tomllib.loads(dumps_toml(c))) == c``."""
    data = config_to_dict(cfg)
    reqs = data.pop("requirements")
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for k, v in data.items():
        if isinstance(v, dict):
            lines.append("")
            lines.append(f"[{k}]")
            lines.extend(f"{sk} = {_toml_value(sv)}" for sk, sv in v.items())
    for r in reqs:
        lines.append("")
        lines.append("[[requirements]]")
        lines.extend(f"{sk} = {_toml_value(sv)}" for sk, sv in r.items())
    return "\n".join(lines) + "\n"


def initial_weights(cfg: TunerConfig, default: str = "fig5"):
    """The starting :class:`jglocal.params.Weights` of ``cfg.weights.init``; ``"auto"`` takes
    ``default``, the objective's own choice (``INITIAL`` of its module in
    :mod:`tuning.objectives`: the paper's Fig. 5 weights for section5, the vehicle weights for
    the vehicle objective)."""
    import jglocal

    init = default if cfg.weights.init == "auto" else cfg.weights.init
    if init == "vehicle":
        return jglocal.vehicle_weights()
    return jglocal.paper_weights(init)
