"""Scenarios: TOML files naming what differs from the paper's section IV setup.

A scenario file may hold only the tables and keys below; every value it leaves
out takes the default of the parameter dataclass in `vehicles/` (the one source
of truth for defaults). Unknown keys, wrong types and out-of-range values are a
`ScenarioError` naming the field. Built-in scenarios ship in `sitl/scenarios/`
and are usable by name; any other path to a `.toml` file works too.

    name = "..."            description = "..."
    [run]          delay_s, duration_s, physics_rate_hz, control_rate_hz, seed
    [environment]  noise, wind, drag (booleans)
    [design]       method = "lqr" (q_diag, r_diag) | "place" (poles) | "given" (K)
                   | "delay-aware" (delay_s, robustness, objective; start: q_diag/r_diag
                   or poles), see below
    [quadrotor]    position_m, attitude_deg, + QuadParams fields
    [ugv]          position_m, heading_deg, + UgvParams fields
    [landing]      LandingParams fields     [deck]   DeckParams fields
    [noise]        NoiseParams fields (angles in *_rad)
    [wind]         DrydenParams fields
    [altitude]     AltitudeGains fields     [yaw]    YawGains fields
    [estimator]    EstimatorParams fields
    [failsafe]     FailsafeParams fields (the built-in controllers' radio-loss hold)
    [radio]        loss (probability), jitter_s, outages = [[start_s, length_s], ...]
                   (impairments, every engine, seeded by run.seed: `tandem.comms.radio`)
    [controller]   quad, ugv ("pkg.module:Class" or "path/file.py:Class"; default the
                   built-in halves of (13)), quad_params, ugv_params (tables passed to them)

A delay-aware design (`tandem.analysis.delay_design`, what `tandem design` computes) is
resolved on load: K optimized for delay_s (default: run.delay_s), with a delay margin of
at least robustness × delay_s (default 1.5) and the objective "balanced" (default),
"decay" or "wander", starting from the LQR of q_diag/r_diag (default the default LQR) or
the placement of poles; its wander term uses the scenario's own noise, gusts and drag
(environment flags and [noise], [wind], [quadrotor] drag, control rate, [estimator]),
so "balanced" and "wander" need noise, or wind with drag. Without delay_s in the table
the design follows the run's delay: `with_overrides(delay_s=...)` (tandem run --delay)
designs again for the new τ; with delay_s given the design is pinned to it whatever the
run's delay (a design for one τ tried at another). Results are cached per machine
(`tandem.sitl.design_cache`): the first load costs the optimization, later ones a file
read.

Bounds, checked on load before anything is allocated or run (`validate`; the reasons
beside each constant): the file is a regular file of at most 1 MiB whose tables and arrays
nest at most 32 levels (`tandem.comms.files`); the name is printable (it names the run's
default folder, runs/NAME-TIMESTAMP, made one plain folder name there); the physics rate
at most `MAX_RATE_HZ` (10 kHz), the control rate dividing it, and the run at most
`MAX_STEPS` physics steps (86.4 M, a day at 1 kHz) and `MAX_DURATION_S`; initial positions
within ±`MAX_POSITION_M` (1e6 m), angles within ±`MAX_ANGLE_DEG` (360°); the radio's
jitter and outages within a day, at most 10,000 outages (`tandem.comms.radio`).

A controller reference is resolved on load (module importable with the current folder
and the scenario file's folder on the import path, class with the interface of
`tandem.vehicles.controller_api`), so a bad one is a ScenarioError before anything runs.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path

from tandem.comms.files import (
    MAX_DEPTH,
    SOURCE_LIMIT,
    FileReadError,
    check_regular_file,
    nesting_depth,
    read_text,
)
from tandem.comms.radio import Impairments
from tandem.sitl.sim.control_step import ControllerError, controller_class
from tandem.vehicles.controllers import (
    BUILTIN_CONTROLLERS,
    AltitudeGains,
    EstimatorParams,
    FailsafeParams,
    YawGains,
)
from tandem.vehicles.design import (
    DelayAwareSpec,
    DesignError,
    GainDesign,
    delay_aware_gains,
    from_gains,
    lqr_design,
    place_design,
)
from tandem.vehicles.landing import DeckParams, LandingParams
from tandem.vehicles.quadrotor import QuadParams
from tandem.vehicles.sensors import NoiseParams
from tandem.vehicles.ugv import UgvParams
from tandem.vehicles.wind import DrydenParams

__all__ = [
    "MAX_ANGLE_DEG",
    "MAX_DURATION_S",
    "MAX_POSITION_M",
    "MAX_RATE_HZ",
    "MAX_STEPS",
    "ControllerSpec",
    "Scenario",
    "ScenarioError",
    "builtin_scenarios",
    "load_scenario",
    "read_gains",
    "with_overrides",
]


class ScenarioError(ValueError):
    """A scenario that cannot be loaded; the message names the field."""


@dataclass(frozen=True)
class ControllerSpec:
    """Which onboard controllers a run uses: import references and their params tables."""

    quad: str = BUILTIN_CONTROLLERS["quad"]
    ugv: str = BUILTIN_CONTROLLERS["ugv"]
    quad_params: dict = field(default_factory=dict)
    ugv_params: dict = field(default_factory=dict)
    search_path: tuple[Path, ...] = field(default=(), compare=False)  # import folders

    def to_dict(self) -> dict:
        return {"quad": self.quad, "ugv": self.ugv, "quad_params": dict(self.quad_params),
                "ugv_params": dict(self.ugv_params)}  # fmt: skip

    def check(self) -> None:
        """Import both references and check their interface (ScenarioError if bad)."""
        for ref in (self.quad, self.ugv):
            _check_controller_file(ref)
        try:
            controller_class(self.quad, "quad", self.search_path)
            controller_class(self.ugv, "ugv", self.search_path)
        except ControllerError as exc:
            raise ScenarioError(str(exc)) from None


def _check_controller_file(ref) -> None:
    """A `path/file.py:Class` reference (a module part ending in .py or holding a /) names
    a regular .py file of at most 16 MiB (ScenarioError if not): Python imports only such a
    file, and reading a FIFO or a device would hang or never end. A missing file is left
    to `controller_class` to say."""
    if not isinstance(ref, str) or ref.count(":") != 1:
        return
    module = ref.split(":")[0]
    if not (module.endswith(".py") or "/" in module) or not os.path.lexists(module):
        return
    if not module.endswith(".py"):
        raise ScenarioError(f"controller {ref!r}: {module} is not a Python file (a file "
                            "reference is 'path/file.py:Class')")  # fmt: skip
    try:
        check_regular_file(module, f"controller {ref!r}: file", SOURCE_LIMIT)
    except FileReadError as exc:
        raise ScenarioError(str(exc)) from None


# The longest run accepted (s): a day of sim time (86.4 M physics steps at 1 kHz).
MAX_DURATION_S = 86_400.0
# The fastest physics rate accepted: a 0.1 ms Euler step, ten times the paper's 1 kHz (the
# plants' fastest mode, the attitude loop, is resolved at 1 kHz already); the control rate
# divides it, so it is at most as fast.
MAX_RATE_HZ = 10_000
# The most physics steps a run may take: a day at the default 1 kHz (the longest run
# accepted before rates above 1 kHz were), i.e. 8640 s at 10 kHz. Checked with the rates,
# before anything is allocated: the in-process engine keeps 40 B a physics step for the
# summary (/relative), 3.5 GB at this bound, and with --plots ~0.3 kB (the states too).
MAX_STEPS = 86_400_000
# Initial states: positions within 1000 km of the origin (the in-process engine stops a
# run once the vehicles are 1 km apart), angles within a turn either way.
MAX_POSITION_M = 1e6
MAX_ANGLE_DEG = 360.0


@dataclass(frozen=True)
class Scenario:
    """A fully resolved scenario: everything a run needs, nothing implicit."""

    name: str
    description: str
    delay_s: float
    duration_s: float
    physics_rate_hz: int
    control_rate_hz: int
    seed: int
    noise_on: bool
    wind_on: bool
    drag_on: bool
    design: GainDesign
    quad: QuadParams = QuadParams()
    quad_position_m: tuple[float, float, float] = (5.0, 4.0, 5.0)  # section IV
    quad_attitude_deg: tuple[float, float, float] = (10.0, 10.0, 10.0)  # φ, θ, ψ, section IV
    ugv: UgvParams = UgvParams()
    ugv_position_m: tuple[float, float] = (0.0, 1.0)  # section IV
    ugv_heading_deg: float = 45.0  # section IV
    landing: LandingParams = LandingParams()
    deck: DeckParams = DeckParams()
    noise: NoiseParams = NoiseParams()
    wind: DrydenParams = DrydenParams()
    altitude: AltitudeGains = AltitudeGains()
    yaw: YawGains = YawGains()
    estimator: EstimatorParams = EstimatorParams()
    failsafe: FailsafeParams = FailsafeParams()
    radio: Impairments = Impairments()
    controller: ControllerSpec = ControllerSpec()
    source: str = field(default="", compare=False)

    @property
    def dt_s(self) -> float:
        """Physics step (s)."""
        return 1.0 / self.physics_rate_hz

    @property
    def control_dt_s(self) -> float:
        """Control period (s)."""
        return 1.0 / self.control_rate_hz

    @property
    def physics_per_control(self) -> int:
        """Physics steps per control step."""
        return self.physics_rate_hz // self.control_rate_hz

    @property
    def delay_steps(self) -> int:
        """τ in control steps (exact: checked on load)."""
        return round(self.delay_s * self.control_rate_hz)

    @property
    def n_steps(self) -> int:
        """Physics steps in the run."""
        return round(self.duration_s * self.physics_rate_hz)

    def quad_initial_state(self) -> list[float]:
        """Initial 12-state (2): position and attitude of section IV, rates zero."""
        x, y, z = self.quad_position_m
        phi, theta, psi = (math.radians(a) for a in self.quad_attitude_deg)
        return [x, 0.0, y, 0.0, z, 0.0, phi, 0.0, theta, 0.0, psi, 0.0]

    def ugv_initial_state(self) -> list[float]:
        """Initial [X, Y, θ] (m, m, rad)."""
        return [self.ugv_position_m[0], self.ugv_position_m[1], math.radians(self.ugv_heading_deg)]

    def to_dict(self) -> dict:
        """Everything resolved, JSON-ready (written as the log's metadata)."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, GainDesign | ControllerSpec):
                out[f.name] = v.to_dict()
            elif dataclasses.is_dataclass(v):
                out[f.name] = dataclasses.asdict(v)
            else:
                out[f.name] = v
        return out


_SECTIONS = {
    "quadrotor": QuadParams,
    "ugv": UgvParams,
    "landing": LandingParams,
    "deck": DeckParams,
    "noise": NoiseParams,
    "wind": DrydenParams,
    "altitude": AltitudeGains,
    "yaw": YawGains,
    "estimator": EstimatorParams,
    "failsafe": FailsafeParams,
}
_EXTRA = {
    "quadrotor": {"position_m": 3, "attitude_deg": 3},
    "ugv": {"position_m": 2, "heading_deg": None},
}
_RUN_KEYS = {
    "delay_s": float,
    "duration_s": float,
    "physics_rate_hz": int,
    "control_rate_hz": int,
    "seed": int,
}
_RUN_DEFAULTS = {
    "delay_s": 1.0,
    "duration_s": 120.0,
    "physics_rate_hz": 1000,  # Euler steps of 1 ms, section IV
    "control_rate_hz": 1000,
    "seed": 1,
}
_ENV_KEYS = ("noise", "wind", "drag")


def builtin_scenarios() -> dict[str, Path]:
    """Name → path of each scenario shipped with the package."""
    folder = resources.files("tandem.sitl") / "scenarios"
    return {
        Path(str(p)).stem: Path(str(p))
        for p in sorted(folder.iterdir(), key=lambda p: p.name)
        if p.name.endswith(".toml")
    }


def _number(where: str, v, kind=float):
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ScenarioError(f"{where}: expected a number, got {v!r}")
    if kind is int:
        if isinstance(v, float) and not v.is_integer():
            raise ScenarioError(f"{where}: expected an integer, got {v!r}")
        return int(v)
    if not math.isfinite(v):
        raise ScenarioError(f"{where}: must be finite, got {v!r}")
    return float(v)


def _vector(where: str, v, n: int) -> tuple[float, ...]:
    if not isinstance(v, list) or len(v) != n:
        raise ScenarioError(f"{where}: expected a list of {n} numbers, got {v!r}")
    return tuple(_number(f"{where}[{i}]", x) for i, x in enumerate(v))


def _section(where: str, cls, table: dict, extra: dict | None):
    if not isinstance(table, dict):
        raise ScenarioError(f"{where}: expected a table")
    known = {f.name: f for f in fields(cls)}
    kwargs, extras = {}, {}
    for key, v in table.items():
        if extra and key in extra:
            n = extra[key]
            extras[key] = (
                _number(f"{where}.{key}", v) if n is None else _vector(f"{where}.{key}", v, n)
            )
            continue
        if key not in known:
            allowed = sorted(set(known) | set(extra or {}))
            raise ScenarioError(f"{where}.{key}: unknown key (allowed: {', '.join(allowed)})")
        default = getattr(cls(), key)
        if isinstance(default, bool):
            if not isinstance(v, bool):
                raise ScenarioError(f"{where}.{key}: expected true or false, got {v!r}")
            kwargs[key] = v
        elif isinstance(default, str):
            if not isinstance(v, str):
                raise ScenarioError(f"{where}.{key}: expected a string, got {v!r}")
            kwargs[key] = v
        elif isinstance(default, tuple):
            kwargs[key] = _vector(f"{where}.{key}", v, len(default))
        else:
            kwargs[key] = _number(f"{where}.{key}", v)
    try:
        return cls(**kwargs), extras
    except ValueError as exc:
        raise ScenarioError(f"{where}: {exc}") from None


_DESIGN_KEYS = {
    "lqr": {"q_diag", "r_diag"},
    "place": {"poles"},
    "given": {"K"},
    "delay-aware": {"delay_s", "robustness", "objective", "q_diag", "r_diag", "poles"},
}
_OBJECTIVES = ("balanced", "decay", "wander")  # tandem.analysis.delay_design.OBJECTIVES


def _design(where: str, table: dict) -> GainDesign | DelayAwareSpec:
    """The [design] table: a design, or for "delay-aware" its spec, resolved later
    (`_delay_aware`: it needs the run's delay and the wander model of the whole scenario)."""
    if not isinstance(table, dict):
        raise ScenarioError(f"{where}: expected a table")
    method = table.get("method", "lqr")
    if not isinstance(method, str) or method not in _DESIGN_KEYS:
        raise ScenarioError(
            f"{where}.method: must be lqr, place, given or delay-aware, got {method!r}"
        )
    for key in table:
        if key != "method" and key not in _DESIGN_KEYS[method]:
            allowed = ", ".join(sorted(_DESIGN_KEYS[method]))
            raise ScenarioError(
                f"{where}.{key}: unknown key for method {method!r} (allowed: {allowed})"
            )
    try:
        if method == "delay-aware":
            return _delay_aware_spec(where, table)
        if method == "lqr":
            kw = {}
            if "q_diag" in table:
                kw["q_diag"] = _vector(f"{where}.q_diag", table["q_diag"], 4)
            if "r_diag" in table:
                kw["r_diag"] = _vector(f"{where}.r_diag", table["r_diag"], 2)
            return lqr_design(**kw)
        if method == "place":
            if "poles" not in table:
                raise ScenarioError(f"{where}.poles: required for method 'place'")
            return place_design(_vector(f"{where}.poles", table["poles"], 4))
        if "K" not in table or not isinstance(table["K"], list) or len(table["K"]) != 2:
            raise ScenarioError(f"{where}.K: expected two rows of 4 numbers")
        return from_gains([_vector(f"{where}.K[{i}]", r, 4) for i, r in enumerate(table["K"])])
    except DesignError as exc:
        raise ScenarioError(f"{where}: {exc}") from None


def _delay_aware_spec(where: str, table: dict) -> DelayAwareSpec:
    """Options of a delay-aware design, checked (delay_s 0 here: taken from the run)."""
    kw: dict = {}
    if "delay_s" in table:
        tau = _number(f"{where}.delay_s", table["delay_s"])
        if not tau > 0.0:
            raise ScenarioError(f"{where}.delay_s: must be positive, got {tau:g}")
        kw.update(delay_s=tau, delay_from="design")
    else:
        kw.update(delay_s=0.0, delay_from="run")
    if "robustness" in table:
        r = _number(f"{where}.robustness", table["robustness"])
        if not r >= 1.0:
            raise ScenarioError(f"{where}.robustness: must be at least 1, got {r:g}")
        kw["robustness"] = r
    if "objective" in table:
        obj = table["objective"]
        if obj not in _OBJECTIVES:
            raise ScenarioError(
                f"{where}.objective: must be one of {', '.join(_OBJECTIVES)}, got {obj!r}"
            )
        kw["objective"] = obj
    if "poles" in table:
        if "q_diag" in table or "r_diag" in table:
            raise ScenarioError(
                f"{where}.poles: the start is either poles or q_diag/r_diag, not both"
            )
        poles = _vector(f"{where}.poles", table["poles"], 4)
        if any(p >= 0.0 for p in poles):
            raise ScenarioError(f"{where}.poles: must be negative, got {list(poles)}")
        kw.update(start_method="place", start_poles=tuple(complex(p) for p in poles))
    else:
        lqr_kw = {}
        for key, n in (("q_diag", 4), ("r_diag", 2)):
            if key in table:
                lqr_kw[key] = _vector(f"{where}.{key}", table[key], n)
        try:
            lqr_design(**lqr_kw)  # the start must exist (cheap: NumPy only)
        except DesignError as exc:
            raise ScenarioError(f"{where}.{'/'.join(lqr_kw) or 'start'}: {exc}") from None
        kw.update(start_method="lqr", start_q_diag=lqr_kw.get("q_diag"),
                  start_r_diag=lqr_kw.get("r_diag"))  # fmt: skip
    return DelayAwareSpec(**kw)


def _delay_aware(s: Scenario, spec: DelayAwareSpec, where: str = "design") -> GainDesign:
    """The design of spec for scenario s (its run delay unless pinned, its wander model),
    from the design cache or optimized; ScenarioError naming the field when impossible."""
    from tandem.analysis.errors import AnalysisError
    from tandem.analysis.wander import WanderModel
    from tandem.sitl.design_cache import resolve_design

    if spec.delay_from == "run":
        spec = dataclasses.replace(spec, delay_s=s.delay_s)
    model = WanderModel.from_scenario(s)
    gusts = model.wind is not None and model.drag_per_mass_1pm > 0.0
    if spec.objective != "decay" and model.noise is None and not gusts:
        raise ScenarioError(
            f"{where}.objective: {spec.objective!r} weighs the predicted wander, but the "
            "scenario has no noise and no gusts acting through drag (environment): "
            'use objective = "decay"'
        )
    try:
        d = resolve_design(spec, model)
    except AnalysisError as exc:
        raise ScenarioError(
            f"{where}: delay-aware design at τ = {spec.delay_s:g} s: {exc}"
        ) from None
    except DesignError as exc:
        raise ScenarioError(f"{where}: start: {exc}") from None
    spec = dataclasses.replace(
        spec,
        margin_s=d.margin_s,
        rightmost_per_s=d.rightmost_per_s,
        predicted_wander_m=d.predicted_wander_m,
        objective_value=d.objective_value,
        wall_time_s=d.wall_time_s,
        cache_key=d.key,
    )
    try:
        return delay_aware_gains(d.K, spec)
    except DesignError as exc:
        raise ScenarioError(f"{where}: {exc}") from None


def _radio(table) -> Impairments:
    """The `[radio]` table: loss, jitter_s, outages = [[start_s, length_s], ...]."""
    if not isinstance(table, dict):
        raise ScenarioError("radio: expected a table")
    kw: dict = {}
    for key, value in table.items():
        if key in ("loss", "jitter_s"):
            kw[key] = _number(f"radio.{key}", value)
        elif key == "outages":
            if not isinstance(value, list):
                raise ScenarioError(
                    f"radio.outages: expected a list of [start_s, length_s], got {value!r}"
                )
            kw[key] = tuple(_vector(f"radio.outages[{i}]", o, 2) for i, o in enumerate(value))
        else:
            raise ScenarioError(f"radio.{key}: unknown key (allowed: jitter_s, loss, outages)")
    try:
        return Impairments(**kw)
    except ValueError as exc:
        raise ScenarioError(f"radio: {exc}") from None


def _controller(table, folder: Path) -> ControllerSpec:
    if not isinstance(table, dict):
        raise ScenarioError("controller: expected a table")
    allowed = ("quad", "ugv", "quad_params", "ugv_params")
    kw: dict = {}
    for key, value in table.items():
        if key not in allowed:
            raise ScenarioError(f"controller.{key}: unknown key (allowed: {', '.join(allowed)})")
        if key.endswith("_params"):
            if not isinstance(value, dict):
                raise ScenarioError(f"controller.{key}: expected a table")
        elif not isinstance(value, str):
            raise ScenarioError(f"controller.{key}: expected 'pkg.module:Class', got {value!r}")
        elif ".py:" in value and not Path(value.split(":")[0]).is_absolute():
            kw[key] = str(folder / value)  # a file path is relative to the scenario's folder
            continue
        kw[key] = value
    spec = ControllerSpec(**kw, search_path=(Path.cwd(), folder))
    spec.check()
    return spec


def _resolve(raw: dict, source: str, default_name: str) -> Scenario:
    allowed = {"name", "description", "run", "environment", "design", "controller", "radio",
               *_SECTIONS}  # fmt: skip
    for key in raw:
        if key not in allowed:
            raise ScenarioError(f"{key}: unknown key (allowed: {', '.join(sorted(allowed))})")
    name = raw.get("name", default_name)
    desc = raw.get("description", "")
    if not isinstance(name, str) or not isinstance(desc, str):
        raise ScenarioError("name and description must be strings")
    if not name or not name.isprintable():  # it names the run's folder and prints on a line
        raise ScenarioError(f"name: must be printable text, no control characters, got {name!r}")
    for sec in ("run", "environment"):
        if not isinstance(raw.get(sec, {}), dict):
            raise ScenarioError(f"{sec}: expected a table, got {raw[sec]!r}")
    run = dict(_RUN_DEFAULTS)
    for key, v in raw.get("run", {}).items():
        if key not in _RUN_KEYS:
            raise ScenarioError(f"run.{key}: unknown key (allowed: {', '.join(_RUN_KEYS)})")
        run[key] = _number(f"run.{key}", v, _RUN_KEYS[key])
    env = {k: False for k in _ENV_KEYS}
    for key, v in raw.get("environment", {}).items():
        if key not in _ENV_KEYS:
            raise ScenarioError(f"environment.{key}: unknown key (allowed: noise, wind, drag)")
        if not isinstance(v, bool):
            raise ScenarioError(f"environment.{key}: expected true or false, got {v!r}")
        env[key] = v
    design = _design("design", raw.get("design", {}))
    pending = design if isinstance(design, DelayAwareSpec) else None
    if pending is not None:
        design = lqr_design()  # a stand-in until the scenario is checked (see below)
    kwargs: dict = {}
    for sec, cls in _SECTIONS.items():
        obj, extras = _section(sec, cls, raw.get(sec, {}), _EXTRA.get(sec))
        kwargs[{"quadrotor": "quad"}.get(sec, sec)] = obj
        for key, v in extras.items():
            kwargs[f"{ {'quadrotor': 'quad'}.get(sec, sec) }_{key}"] = v
    controller = _controller(raw.get("controller", {}), Path(source).resolve().parent)
    scenario = Scenario(
        name=name,
        description=desc,
        delay_s=run["delay_s"],
        duration_s=run["duration_s"],
        physics_rate_hz=run["physics_rate_hz"],
        control_rate_hz=run["control_rate_hz"],
        seed=run["seed"],
        noise_on=env["noise"],
        wind_on=env["wind"],
        drag_on=env["drag"],
        design=design,
        radio=_radio(raw.get("radio", {})),
        controller=controller,
        source=source,
        **kwargs,
    )
    validate(scenario)
    if pending is not None:
        scenario = dataclasses.replace(scenario, design=_delay_aware(scenario, pending))
    return scenario


def validate(s: Scenario) -> None:
    """Check the run settings; raise ScenarioError naming the field."""
    if s.physics_rate_hz <= 0:
        raise ScenarioError(f"run.physics_rate_hz: must be positive, got {s.physics_rate_hz}")
    if s.control_rate_hz <= 0:
        raise ScenarioError(f"run.control_rate_hz: must be positive, got {s.control_rate_hz}")
    if s.physics_rate_hz > MAX_RATE_HZ:
        raise ScenarioError(
            f"run.physics_rate_hz: at most {MAX_RATE_HZ} Hz, got {s.physics_rate_hz}"
        )
    if s.physics_rate_hz % s.control_rate_hz:
        raise ScenarioError(
            f"run.control_rate_hz: {s.control_rate_hz} Hz does not divide "
            f"run.physics_rate_hz {s.physics_rate_hz} Hz (rates must be integer multiples)"
        )
    if not s.duration_s > 0.0:
        raise ScenarioError(f"run.duration_s: must be positive, got {s.duration_s}")
    if s.duration_s > MAX_DURATION_S:
        raise ScenarioError(
            f"run.duration_s: {s.duration_s:g} s is longer than the longest run, "
            f"{MAX_DURATION_S:g} s"
        )
    if s.duration_s * s.physics_rate_hz > MAX_STEPS:
        raise ScenarioError(
            f"run.duration_s: {s.duration_s:g} s at run.physics_rate_hz {s.physics_rate_hz} Hz "
            f"is {s.duration_s * s.physics_rate_hz:.4g} physics steps, more than the most a "
            f"run may take, {MAX_STEPS:,} (a day at 1 kHz)"
        )
    if abs(s.duration_s * s.physics_rate_hz - round(s.duration_s * s.physics_rate_hz)) > 1e-6:
        raise ScenarioError(f"run.duration_s: {s.duration_s} s is not a whole number of steps")
    if s.delay_s < 0.0:
        raise ScenarioError(f"run.delay_s: must be non-negative, got {s.delay_s}")
    if s.delay_s > MAX_DURATION_S:
        raise ScenarioError(
            f"run.delay_s: {s.delay_s:g} s is longer than the longest run, {MAX_DURATION_S:g} s"
        )
    steps = s.delay_s * s.control_rate_hz
    if abs(steps - round(steps)) > 1e-6:
        raise ScenarioError(
            f"run.delay_s: {s.delay_s} s is not a whole number of control steps "
            f"({1.0 / s.control_rate_hz:g} s at {s.control_rate_hz} Hz)"
        )
    if round(steps) < 1:
        raise ScenarioError(f"run.delay_s: must be at least one control step, got {s.delay_s}")
    if s.seed < 0:
        raise ScenarioError(f"run.seed: must be non-negative, got {s.seed}")
    for where, values, bound, unit in (
        ("quadrotor.position_m", s.quad_position_m, MAX_POSITION_M, "m"),
        ("quadrotor.attitude_deg", s.quad_attitude_deg, MAX_ANGLE_DEG, "°"),
        ("ugv.position_m", s.ugv_position_m, MAX_POSITION_M, "m"),
        ("ugv.heading_deg", (s.ugv_heading_deg,), MAX_ANGLE_DEG, "°"),
    ):
        for v in values:
            if not (math.isfinite(v) and abs(v) <= bound):
                raise ScenarioError(
                    f"{where}: each value must be within ±{bound:g} {unit}, got {v:.7g}"
                )
    if s.quad_position_m[2] <= 0.0:
        raise ScenarioError("quadrotor.position_m: initial height must be positive")


_TOO_DEEP = object()  # what a parse that recursed too deep gives


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a built-in scenario by name, or a TOML file by path."""
    builtin = builtin_scenarios()
    text_path = str(name_or_path)
    if text_path in builtin:
        path = builtin[text_path]
    else:
        path = Path(text_path)
        if not path.exists():
            raise ScenarioError(
                f"no scenario named {text_path!r} (built-in: {', '.join(builtin)}) and no such file"
            )
    try:
        text = read_text(path)  # a regular file (not a FIFO or a device) of at most 1 MiB
    except FileReadError as exc:
        raise ScenarioError(str(exc)) from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    except RecursionError:  # (Python's parsers recurse: past ~1000 levels)
        raw = _TOO_DEEP
    if raw is _TOO_DEEP or nesting_depth(raw) > MAX_DEPTH:
        raise ScenarioError(f"{path}: tables and arrays nested deeper than {MAX_DEPTH} levels")
    return _resolve(raw, str(path), path.stem)


# keys of a gains file: {"K": ...} (what `tandem design --out` writes) or a design record
GAINS_KEYS = frozenset(
    {"K", "method", "poles", "q_diag", "r_diag", "closed_loop_poles", "delay_aware"}
)


def read_gains(path: str | Path, option: str = "--gains") -> GainDesign:
    """The design of a gains file, `{"K": [[4 numbers], [4 numbers]]}` (a design record's
    other keys are allowed and ignored): "given" with that K. ScenarioError (one line)
    for a file that cannot be read or is not such an object; DesignError for a K that is
    not a stabilizing 2×4 gain."""
    import json

    p = Path(path)
    try:
        raw = json.loads(read_text(p, option))  # a regular file of at most 1 MiB
    except FileReadError as exc:
        raise ScenarioError(str(exc)) from None
    except json.JSONDecodeError as exc:
        raise ScenarioError(
            f"{option} {p}: invalid JSON: {exc.msg} (line {exc.lineno}, column {exc.colno})"
        ) from None
    except RecursionError:  # (Python's parsers recurse: past ~1000 levels)
        raw = _TOO_DEEP
    if raw is _TOO_DEEP or nesting_depth(raw) > MAX_DEPTH:
        raise ScenarioError(f"{option} {p}: arrays and objects nested deeper than "
                            f"{MAX_DEPTH} levels")  # fmt: skip
    if not isinstance(raw, dict) or "K" not in raw:
        raise ScenarioError(
            f'{option} {p}: expected a JSON object {{"K": [[4 numbers], [4 numbers]]}}'
        )
    unknown = sorted(set(raw) - GAINS_KEYS)
    if unknown:
        raise ScenarioError(f"{option} {p}: unknown keys {', '.join(unknown)} "
                            f"(allowed: {', '.join(sorted(GAINS_KEYS))})")  # fmt: skip
    import numpy as np

    try:
        K = np.asarray(raw["K"], dtype=float)
    except (TypeError, ValueError):
        raise ScenarioError(f"{option} {p}: K is not a numeric 2×4 matrix") from None
    return from_gains(K)  # DesignError (shape, NaN, not stabilizing): one line, exit 2


def with_overrides(
    s: Scenario,
    delay_s: float | None = None,
    duration_s: float | None = None,
    seed: int | None = None,
    quad_controller: str | None = None,
    ugv_controller: str | None = None,
    radio: Impairments | None = None,
    *,
    redesign: bool = True,
    gains: GainDesign | None = None,
) -> Scenario:
    """The scenario with command-line overrides applied and checked.

    radio: impairments replacing the scenario's `[radio]` table.
    gains: a design replacing the scenario's (`tandem run --gains FILE`, `read_gains`).

    A delay-aware design that follows the run's delay (no `delay_s` in its table) is
    designed again for a new delay_s (from the design cache when it has been before);
    redesign=False keeps its K (e.g. a sweep of one K over delays). A pinned one stays.

    A controller given here replaces the scenario's (its params table is dropped, since it
    was written for the other class); references resolve from the current folder.
    """
    changes: dict = {}
    if quad_controller is not None or ugv_controller is not None:
        c = s.controller
        spec = dataclasses.replace(
            c,
            quad=quad_controller or c.quad,
            ugv=ugv_controller or c.ugv,
            quad_params=c.quad_params if quad_controller is None else {},
            ugv_params=c.ugv_params if ugv_controller is None else {},
            search_path=(Path.cwd(), *c.search_path),
        )
        spec.check()
        changes["controller"] = spec
    for key, given in (("delay_s", delay_s), ("duration_s", duration_s)):
        if given is None:
            continue
        value = float(given)
        if not math.isfinite(value):
            raise ScenarioError(f"--{key[:-2]}: must be a finite number of seconds, got {value}")
        changes[key] = value
    if seed is not None:
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise ScenarioError(f"seed: expected an integer, got {seed!r}")
        changes["seed"] = seed
    if radio is not None:
        changes["radio"] = radio
    if gains is not None:
        changes["design"] = gains
    out = dataclasses.replace(s, **changes)
    validate(out)
    spec = out.design.delay_aware
    if (redesign and spec is not None and spec.delay_from == "run"
            and out.delay_s != spec.delay_s):  # fmt: skip
        out = dataclasses.replace(out, design=_delay_aware(out, spec))
    return out
