"""The daemon's TOML configuration, validated with pydantic.

``load_config(path)`` returns a :class:`Config` or raises :class:`ConfigError` with ONE line naming
the file and the field, e.g. ``calsvc.toml: cells.motta.robot.port: field required``. Robot and
instrument tables are validated against the installed plugin's own ``Config`` model.

A string ``"${emulator:NAME}"`` in a device table stands for the address of the emulator NAME that
the cell's ``[cells.<name>.sim]`` section starts in-process (a pty path or host:port).
"""

from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from calsvc.core.priors import PriorError, Priors, apply_spec
from calsvc.plugins import PluginLoadError, Registry, registry

EMULATOR_REF = re.compile(r"^\$\{emulator:([A-Za-z0-9_.-]+)\}$")
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


class ConfigError(ValueError):
    """A bad configuration: one line naming the file and the field."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ZenohConfig(_Model):
    """How the daemon joins zenoh. Everything here is passed through to ``zenoh.Config``."""

    mode: Literal["peer", "client", "router"] = Field(default="peer", description="zenoh session mode")
    listen: list[str] = Field(default_factory=lambda: [DEFAULT_ENDPOINT],
                              description="endpoints to listen on (the embedded default: loopback only)")
    connect: list[str] = Field(default_factory=list, description="endpoints (routers, peers) to connect to")
    multicast_scouting: bool = Field(default=False, description="zenoh multicast scouting (off: loopback only)")
    config_file: str | None = Field(default=None, description="a zenoh json5 config file to start from")
    credentials: Path | None = Field(
        default=None, description="local-only with credentials: a file of `user:password` lines (0600, e.g. "
        "a systemd credential); every peer or client must give one of them (zenoh usrpwd), so a local "
        "account without a password cannot drive the robot. Clients: `--credentials FILE` (one line)")
    overrides: dict[str, Any] = Field(
        default_factory=dict,
        description="json5 paths -> values inserted verbatim, e.g. TLS or user/password: "
        '{"transport/link/tls/root_ca_certificate" = "ca.pem", "transport/auth/usrpwd/user" = "cell1"}',
    )

    def to_zenoh(self) -> Any:
        import zenoh

        conf = zenoh.Config.from_file(self.config_file) if self.config_file else zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(self.listen))
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(self.connect))
        if self.credentials is not None:
            conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(self.credentials)))
        for key, value in self.overrides.items():
            conf.insert_json5(key, json.dumps(value))
        return conf

    def client(self) -> ZenohConfig:
        """The configuration a local client uses to reach a daemon configured with this one."""
        if self.mode == "client" or not self.listen:
            return self.model_copy(update={"listen": [], "credentials": None})
        return self.model_copy(update={"mode": "client" if self.mode == "router" else "peer", "credentials": None,
                                       "listen": [], "connect": self.listen + self.connect})


class ServiceConfig(_Model):
    state_dir: Path = Field(default=Path("/var/lib/calsvc"), description="journal and result directories")
    zenoh: ZenohConfig = Field(default_factory=ZenohConfig)
    status_interval: float = Field(default=1.0, gt=0, description="seconds between cell state publications")


class ModelConfig(_Model):
    """The nominal kinematic model: a bundled robot, or a URDF file and the tip frame."""

    robot: str | None = Field(default=None, description="bundled model name (see `calsvc robots`)")
    urdf: Path | None = Field(default=None, description="nominal URDF (with `tip`)")
    tip: str | None = Field(default=None, description="the frame the markers hang from")
    level: Literal["auto", "nominal", "frame", "offsets", "geometric", "compliance", "cyclic"] = Field(
        default="auto", description="model level identified after a campaign; auto: chosen by cross-validation")
    folds: int = Field(default=5, ge=2, description="cross-validation folds of level = auto")
    payload: float = Field(default=0.0, ge=0, description="kg at the tip: gravity torques of the compliance levels")
    payload_com: tuple[float, float, float] = Field(default=(0.0, 0.0, 0.0),
                                                    description="payload centre of mass in the tip frame (m)")

    @model_validator(mode="after")
    def _one_source(self) -> ModelConfig:
        if (self.robot is None) == (self.urdf is None):
            raise ValueError("give exactly one of robot = NAME or urdf = PATH")
        if self.urdf is not None and self.tip is None:
            raise ValueError("tip is required with urdf")
        return self


class EnvelopeConfig(_Model):
    """An axis-aligned box in the robot base frame that the tip and every marker must stay in (m)."""

    min: tuple[float, float, float]
    max: tuple[float, float, float]

    @model_validator(mode="after")
    def _ordered(self) -> EnvelopeConfig:
        if any(lo >= hi for lo, hi in zip(self.min, self.max, strict=True)):
            raise ValueError("every min must be below its max")
        return self

    def contains(self, points: np.ndarray) -> bool:
        pts = np.atleast_2d(points)
        return bool(np.all((pts >= np.array(self.min)) & (pts <= np.array(self.max))))


class SafetyConfig(_Model):
    joint_limits_deg: dict[str, tuple[float, float]] = Field(
        default_factory=dict,
        description="joint name (or 1-based index) -> [lower, upper] in degrees (metres for prismatic), "
        "inside the model's limits",
    )
    envelope: EnvelopeConfig | None = Field(default=None, description="workspace box in the robot base frame")


class MeasureConfig(_Model):
    repeats: int = Field(default=3, ge=1, description="measurements per pose, averaged")
    spread_factor: float = Field(
        default=4.0, gt=0, description="reject a pose's repeats when their spread exceeds this x the stated sigma")
    remeasure: int = Field(default=2, ge=0, description="re-measurements of a rejected pose before skipping it")
    settle_timeout: float = Field(default=60.0, gt=0, description="seconds a move may take to settle")
    settle_delay: float = Field(default=0.0, ge=0, description="extra seconds to wait after settling")
    device_timeout: float = Field(
        default=30.0, gt=0, le=3600, description="deadline of any one device call (move, read, measure, a "
        "settle chunk): past it the device is declared faulted and the campaign pauses with the reason")


class RetryConfig(_Model):
    device: int = Field(default=2, ge=0, description="retries of a failed device verb before pausing")
    delay: float = Field(default=0.2, ge=0, description="seconds between retries")


class SimConfig(_Model):
    """An in-process simulated world for this cell, shared by `sim` drivers and emulators."""

    preset: str = Field(default="motta", description="world preset (see calsvc.sim.cells)")
    seed: int = 0
    time_scale: float = Field(default=0.0, ge=0, description="0: instantaneous motion, 1: real speed")
    world: str | None = Field(default=None, description="name `sim` drivers use (default: the cell name)")
    emulators: dict[str, dict[str, Any]] = Field(
        default_factory=dict, description='emulators to start on the world: NAME -> options; '
        'refer to one\'s address as "${emulator:NAME}"')
    deterministic_noise: bool = Field(
        default=True, description="reseed the world's noise per (campaign seed, pose, repeat) so that a "
        "resumed campaign measures what an uninterrupted one would (exactly so with idealised = true: the "
        "world's motion history, thermal warm-up and backlash, restarts with the daemon's process)")
    idealised: bool = Field(
        default=False, description="only the preset's geometric errors and instrument noise, none of its "
        "motion-history or unmodelled terms (calsvc.sim.cells.idealised): for tests that need a restarted "
        "world to be the same world")
    instruments: dict[str, dict[str, Any]] = Field(
        default_factory=dict, description="instruments placed in the world besides the preset's (or replacing "
        "one of its names): NAME -> {pose = {xyz, rpy}, noise = {kind, sigma, per_metre, angular_sigma, "
        "max_range}, line_of_sight}, metres and radians (calsvc.sim.world.InstrumentSpec)")

    def world_config(self) -> Any:
        """The cell's WorldConfig: the preset, this seed and time scale, the placed instruments.

        Raises pydantic's ValidationError for a bad placed instrument (the config check names it)."""
        from calsvc.sim.cells import preset
        from calsvc.sim.world import InstrumentSpec

        config = preset(self.preset, seed=self.seed, time_scale=self.time_scale)
        for name, spec in self.instruments.items():
            config.instruments[name] = InstrumentSpec.model_validate(spec)
        if self.idealised:
            from calsvc.sim.cells import idealised

            config = idealised(config)
        return config


class VerifyConfig(_Model):
    """The verification phase after identification (targets from the campaign's verification plans)."""

    mode: Literal["joints", "cartesian"] = Field(
        default="joints", description="joints: corrected joint targets (IK on the calibrated model); cartesian: "
        "filtered Cartesian targets, solved by the controller's nominal model")
    nominal: bool = Field(default=True, description="also move to every target with the nominal model (the "
                          "measured 'before'); ISO 9283 plans always run both")


class CellConfig(_Model):
    robot: dict[str, Any] = Field(description="robot driver table: driver = NAME plus the plugin's fields")
    instruments: list[dict[str, Any]] = Field(min_length=1, description="instrument driver tables")
    model: ModelConfig
    markers: dict[str, tuple[float, float, float]] = Field(
        default_factory=lambda: {"tcp": (0.0, 0.0, 0.0)}, description="marker name -> xyz in the tip frame (m)")
    safety: SafetyConfig = Field(default_factory=SafetyConfig)
    measure: MeasureConfig = Field(default_factory=MeasureConfig)
    retries: RetryConfig = Field(default_factory=RetryConfig)
    priors: dict[str, str] = Field(
        default_factory=dict,
        description='identification priors, NAME -> 1-sigma with a unit or "free", as `calsvc identify --prior`: '
        'a group (lengths, angles, joint-offsets, markers, base) or a parameter / prefix (joint2.q0, joint6.); '
        'e.g. {"joint-offsets": "2mrad", "markers": "1mm"}. Unset groups keep the defaults '
        "(lengths 1mm, angles 2mrad, joint-offsets 5mrad, markers 5mm, base free)")
    verify: VerifyConfig = Field(default_factory=VerifyConfig)
    sim: SimConfig | None = None
    auto_resume: bool = Field(
        default=False, description="resume this cell's unfinished campaign by itself when the daemon starts "
        "(after a restart or a reboot); default: it waits, paused, for `calsvc campaign resume`")

    @field_validator("markers")
    @classmethod
    def _markers_in_metres(cls, markers: dict[str, tuple[float, float, float]]) -> dict[str, tuple[float, float, float]]:
        # A marker 3 m from the flange is not a marker: such offsets are millimetres (all named at once).
        bad = [f"{name} ({', '.join(f'{v:g}' for v in xyz)})" for name, xyz in markers.items()
               if max(abs(v) for v in xyz) > 3.0]
        if bad:
            raise ValueError(f"offsets {'; '.join(bad)} look like millimetres: marker offsets are metres")
        return markers

    @field_validator("priors")
    @classmethod
    def _priors_parse(cls, value: dict[str, str]) -> dict[str, str]:
        prior_set(value)
        return value

    def identify_priors(self) -> Priors:
        """The priors this cell's identification uses."""
        return prior_set(self.priors)


def prior_set(specs: dict[str, str]) -> Priors:
    priors = Priors()
    try:
        for name, value in specs.items():
            priors = apply_spec(priors, f"{name}={value}")
    except PriorError as exc:
        raise ValueError(str(exc)) from None
    return priors


class Config(_Model):
    service: ServiceConfig = Field(default_factory=ServiceConfig)
    cells: dict[str, CellConfig] = Field(min_length=1)


def _loc(parts: tuple[int | str, ...]) -> str:
    out = ""
    for p in parts:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out


def _first_error(exc: ValidationError, prefix: tuple[int | str, ...] = ()) -> str:
    errors = exc.errors()
    err = errors[0]
    msg = str(err["msg"])
    msg = msg.removeprefix("Value error, ")
    msg = msg[:1].lower() + msg[1:]
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    return f"{_loc(prefix + tuple(err['loc']))}: {msg}{more}"


def _check_device(reg: Registry, kind: str, table: dict[str, Any], loc: tuple[int | str, ...]) -> str | None:
    driver = table.get("driver")
    if driver is None:
        return f"{_loc(loc + ('driver',))}: field required"
    if not isinstance(driver, str):
        return f"{_loc(loc + ('driver',))}: must be a plugin name"
    try:
        model = reg.config_model(kind, driver)
    except PluginLoadError as exc:
        return f"{_loc(loc + ('driver',))}: {exc}"
    try:
        model.model_validate(table)
    except ValidationError as exc:
        return _first_error(exc, loc)
    return None


def _check_cell(reg: Registry, name: str, cell: CellConfig) -> str | None:
    loc: tuple[int | str, ...] = ("cells", name)
    if not re.match(r"^[A-Za-z0-9_-]+$", name):
        return f"cells.{name}: a cell name may hold letters, digits, '-' and '_' only (it is a zenoh key chunk)"
    problem = _check_device(reg, "robot", cell.robot, loc + ("robot",))
    if problem:
        return problem
    for i, inst in enumerate(cell.instruments):
        problem = _check_device(reg, "instrument", inst, loc + ("instruments", i))
        if problem:
            return problem
    for path, value in _strings(cell.robot, loc + ("robot",)) + [
        item for i, t in enumerate(cell.instruments) for item in _strings(t, loc + ("instruments", i))
    ]:
        m = EMULATOR_REF.match(value)
        if m and (cell.sim is None or m.group(1) not in cell.sim.emulators):
            return f"{_loc(path)}: {value} names no emulator of [{_loc(loc)}.sim.emulators]"
    if cell.sim is not None:
        from calsvc.sim.cells import names as preset_names

        if cell.sim.preset not in preset_names():
            return f"{_loc(loc + ('sim', 'preset'))}: no preset {cell.sim.preset!r} ({', '.join(preset_names())})"
        for emu in cell.sim.emulators:
            try:
                reg.get("emulator", emu)
            except PluginLoadError as exc:
                return f"{_loc(loc + ('sim', 'emulators', emu))}: {exc}"
        from calsvc.sim.world import InstrumentSpec

        for inst_name, spec in cell.sim.instruments.items():
            try:
                InstrumentSpec.model_validate(spec)
            except ValidationError as exc:
                return _first_error(exc, loc + ("sim", "instruments", inst_name))
    try:
        chain = load_cell_model(cell).chain
    except ValueError as exc:
        return f"{_loc(loc + ('model',))}: {exc}"
    names = chain.joint_names
    for key, (lo, hi) in cell.safety.joint_limits_deg.items():
        idx = _joint_index(key, names)
        where = _loc(loc + ("safety", "joint_limits_deg", key))
        if idx is None:
            return f"{where}: no joint {key!r} (joints: {', '.join(names)} or 1..{len(names)})"
        joint = chain.joints[idx]
        scale = 1.0 if joint.kind == "prismatic" else np.pi / 180
        if lo >= hi or lo * scale < joint.lower - 1e-9 or hi * scale > joint.upper + 1e-9:
            return (f"{where}: [{lo:g}, {hi:g}] must be an interval inside the model's limits "
                    f"[{joint.lower / scale:g}, {joint.upper / scale:g}]")
    return None


def _strings(table: dict[str, Any], loc: tuple[int | str, ...]) -> list[tuple[tuple[int | str, ...], str]]:
    return [(loc + (k,), v) for k, v in table.items() if isinstance(v, str)]


def _joint_index(key: str, names: list[str]) -> int | None:
    if key in names:
        return names.index(key)
    if key.isdigit() and 1 <= int(key) <= len(names):
        return int(key) - 1
    return None


def load_cell_model(cell: CellConfig) -> Any:
    """The cell's nominal ModelSource (raises ValueError with a one-line reason)."""
    from calsvc.io.models import load_model

    m = cell.model
    return load_model(robot=m.robot, urdf=m.urdf, tip=m.tip)


def parse_config(data: dict[str, Any], source: str = "calsvc.toml", reg: Registry | None = None,
                 base: Path | None = None) -> Config:
    """Validate a config mapping; ConfigError names ``source`` and the field.

    Relative paths (state_dir, model.urdf) are taken relative to ``base`` when given.
    """
    try:
        config = Config.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{source}: {_first_error(exc)}") from None
    if base is not None:
        if not config.service.state_dir.is_absolute():
            config.service.state_dir = base / config.service.state_dir
        for cell in config.cells.values():
            if cell.model.urdf is not None and not cell.model.urdf.is_absolute():
                cell.model.urdf = base / cell.model.urdf
    reg = reg or registry()
    for name, cell in config.cells.items():
        problem = _check_cell(reg, name, cell)
        if problem:
            raise ConfigError(f"{source}: {problem}")
    problem = _bind_sim(config)
    if problem:
        raise ConfigError(f"{source}: {problem}")
    return config


def sim_world_name(name: str, cell: CellConfig) -> str | None:
    """The name under which cell ``name``'s simulated world is shared (None without a sim section)."""
    return None if cell.sim is None else (cell.sim.world or name)


def _bind_sim(config: Config) -> str | None:
    """Bind every ``sim`` robot and instrument to a world that exists, filling in the defaults.

    In a cell with a ``[sim]`` section, a ``sim`` device without ``world`` drives that cell's world,
    and a ``sim`` instrument without ``instrument`` measures with the world's only instrument. A
    world no cell creates, an instrument the world lacks, a world simulating another robot than the
    cell's model: each is refused here, naming what exists, never left to make a meaningless run.
    """
    owners: dict[str, str] = {}
    world_configs: dict[str, Any] = {}
    for name, cell in config.cells.items():
        world = sim_world_name(name, cell)
        if world is None or cell.sim is None:
            continue
        if world in owners:
            return (f"cells.{name}.sim.world: {world!r} is already the world of cells.{owners[world]} "
                    "(two cells cannot share one simulated robot)")
        owners[world] = name
        world_configs[world] = cell.sim.world_config()
    known = ", ".join(sorted(owners)) or "none: add a [cells.<name>.sim] section"
    for name, cell in config.cells.items():
        own = sim_world_name(name, cell)
        tables: list[tuple[str, tuple[int | str, ...], dict[str, Any]]] = [("robot", ("robot",), cell.robot)]
        tables += [("instrument", ("instruments", i), t) for i, t in enumerate(cell.instruments)]
        for kind, where, table in tables:
            if table.get("driver") != "sim":
                continue
            loc = ("cells", name) + where
            world = table.get("world", own)
            if world is None:
                return (f"{_loc(loc)}: a sim {kind} needs a simulated world: add [cells.{name}.sim] "
                        f"or name one with world = NAME (known: {known})")
            if world not in world_configs:
                return f"{_loc(loc + ('world',))}: no simulated world {world!r} (known: {known})"
            wc = world_configs[world]
            if kind == "robot" and cell.model.robot is not None and wc.urdf is None and wc.robot != cell.model.robot:
                return (f"{_loc(loc + ('world',))}: world {world!r} simulates robot {wc.robot}, but the cell's "
                        f"model is {cell.model.robot}")
            if kind == "instrument":
                instruments = sorted(wc.instruments)
                chosen = table.get("instrument")
                if chosen is None and len(instruments) != 1:
                    return (f"{_loc(loc + ('instrument',))}: world {world!r} has instruments "
                            f"{', '.join(instruments)}: name one")
                if chosen is not None and chosen not in wc.instruments:
                    return (f"{_loc(loc + ('instrument',))}: world {world!r} has no instrument {chosen!r} "
                            f"(instruments: {', '.join(instruments)}; place one with "
                            f"[cells.{name}.sim.instruments.{chosen}])")
                table.setdefault("instrument", instruments[0])
            table.setdefault("world", world)
        wc = world_configs.get(own) if own is not None else None
        if wc is not None and cell.model.robot is not None and wc.urdf is None and wc.robot != cell.model.robot:
            return (f"cells.{name}.sim.preset: preset {cell.sim.preset!r} simulates robot {wc.robot}, "  # type: ignore[union-attr]
                    f"but the cell's model is {cell.model.robot}")
    return None


def load_config(path: Path | str, reg: Registry | None = None) -> Config:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the configuration: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: not UTF-8 text (byte 0x{exc.object[exc.start]:02x} "
                          f"at offset {exc.start})") from None
    return parse_config(data, str(path), reg, base=path.parent)
