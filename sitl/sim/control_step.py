"""The one control step: every engine drives a vehicle's controller through these.

`QuadStep` and `UgvStep` bind a controller (any object with the interface of
`tandem.vehicles.controller_api`) to the log rows it produces. The in-process engine and
the SITL controller processes (lockstep and real time) call them with the measurement
and the peer samples their transport delivered; the rows of /quad/measured,
/quad/command, /joint, /landing, /ugv/measured, /ugv/command and /failsafe are written
here and nowhere else (/failsafe when a report's `failsafe` state changes). `emit` maps
a topic to a callable taking one row (a tuple, t_s first, in the column order of
`tandem.analysis.logformat.schema.TOPICS`).

Also here: `controller_class`, which turns a `pkg.module:Class` (or `path/file.py:Class`)
reference into a class with the interface checked, and `build_controllers`.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import inspect
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tandem.vehicles.controller_api import (
    QuadInput,
    QuadMeasurement,
    QuadOutput,
    QuadSample,
    UgvInput,
    UgvMeasurement,
    UgvOutput,
    UgvSample,
)

__all__ = [
    "ControllerError",
    "QuadStep",
    "UgvStep",
    "add_controller_arguments",
    "build_controllers",
    "controller_class",
]

Emit = dict[str, Callable[[tuple], Any]]

_new = tuple.__new__  # the records' constructor without its Python-level wrapper (hot path)
# QuadReport's fields in the column order of /quad/command (after u1..u4), /joint and
# /landing: sliced, not read one by one (checked against the schema by a test)
_COMMAND_TERMS = slice(0, 6)
_JOINT_TERMS = slice(6, 12)
_LANDING_TERMS = slice(12, 15)
_FAILSAFE = 15  # QuadReport.failsafe
_UGV_COMMAND_TERMS = slice(0, 2)  # UgvReport's v̄ (its failsafe state goes to /failsafe)
_UGV_FAILSAFE = 2
_QUAD_CODE, _UGV_CODE = 1.0, 2.0  # /failsafe vehicle codes


class ControllerError(ValueError):
    """A controller reference that cannot be used, or a controller that broke its contract."""


class QuadStep:
    """The quadrotor's control step: controller in, command out, rows logged."""

    def __init__(self, controller: Any, emit: Emit) -> None:
        self.controller = controller
        self._step = controller.step
        self._measured = emit["/quad/measured"]
        self._command = emit["/quad/command"]
        self._joint = emit["/joint"]
        self._landing = emit["/landing"]
        self._failsafe = emit["/failsafe"]
        self._state = 0  # the failsafe state last logged
        self.latest: UgvSample | None = None

    def __call__(
        self,
        step: int,
        t_s: float,
        measured: QuadMeasurement,
        on_deck: bool,
        peer: tuple[UgvSample, ...],
    ) -> QuadOutput:
        """Step j at t_s with the UGV samples delivered now (oldest first)."""
        latest = self.latest
        if peer and (latest is None or peer[-1][0] > latest[0]):  # a late sample is older
            latest = self.latest = peer[-1]
        try:
            out = self._step(_new(QuadInput, (step, t_s, measured, on_deck, peer, latest)))
        except Exception as exc:
            raise _failed(self.controller, t_s, exc) from exc
        if type(out) is not QuadOutput:
            raise ControllerError(
                f"{_name(self.controller)}.step returned {type(out).__name__}, not QuadOutput"
            )
        r = out.report
        self._measured((t_s, *measured))
        self._command((t_s, *out.command, *r[_COMMAND_TERMS]))
        self._joint((t_s, *r[_JOINT_TERMS]))
        if r.event:
            self._landing((t_s, *r[_LANDING_TERMS]))
        if r[_FAILSAFE] != self._state:
            self._state = r[_FAILSAFE]
            self._failsafe((t_s, _QUAD_CODE, float(self._state), _age(t_s, latest)))
        return out


class UgvStep:
    """The UGV's control step: controller in, command out, rows logged."""

    def __init__(self, controller: Any, emit: Emit) -> None:
        self.controller = controller
        self._step = controller.step
        self._measured = emit["/ugv/measured"]
        self._command = emit["/ugv/command"]
        self._failsafe = emit["/failsafe"]
        self._state = 0  # the failsafe state last logged
        self.latest: QuadSample | None = None

    def __call__(
        self, step: int, t_s: float, measured: UgvMeasurement, peer: tuple[QuadSample, ...]
    ) -> UgvOutput:
        """Step j at t_s with the quadrotor samples delivered now (oldest first)."""
        latest = self.latest
        if peer and (latest is None or peer[-1][0] > latest[0]):  # a late sample is older
            latest = self.latest = peer[-1]
        try:
            out = self._step(_new(UgvInput, (step, t_s, measured, peer, latest)))
        except Exception as exc:
            raise _failed(self.controller, t_s, exc) from exc
        if type(out) is not UgvOutput:
            raise ControllerError(
                f"{_name(self.controller)}.step returned {type(out).__name__}, not UgvOutput"
            )
        r = out.report
        self._measured((t_s, *measured))
        self._command((t_s, *out.command, *r[_UGV_COMMAND_TERMS]))
        if len(r) > _UGV_FAILSAFE and r[_UGV_FAILSAFE] != self._state:
            self._state = r[_UGV_FAILSAFE]
            self._failsafe((t_s, _UGV_CODE, float(self._state), _age(t_s, latest)))
        return out


def _age(t_s: float, latest) -> float:
    """The age of the newest peer sample at t_s (s), NaN if none."""
    return math.nan if latest is None else t_s - latest[1]


def _failed(controller: Any, t_s: float, exc: Exception) -> ControllerError:
    return ControllerError(f"{_name(controller)}.step failed at t = {t_s:g} s: {exc!r}")


def _name(obj: Any) -> str:
    cls = type(obj)
    return f"{cls.__module__}:{cls.__qualname__}"


def _import_module(ref: str, module: str, search: tuple[Path, ...]):
    if module.endswith(".py") or "/" in module:
        path = Path(module)
        if not path.is_file():
            raise ControllerError(f"controller {ref!r}: no such file {module}")
        spec = importlib.util.spec_from_file_location(f"_tandem_user_{path.stem}", path)
        if spec is None or spec.loader is None:  # (e.g. /etc/passwd: no loader for it)
            raise ControllerError(f"controller {ref!r}: {module} is not a Python file")
        mod = importlib.util.module_from_spec(spec)
        try:
            spec.loader.exec_module(mod)
        except Exception as exc:
            raise ControllerError(f"controller {ref!r}: {module} failed to import: {exc}") from None
        return mod
    for folder in search:
        if str(folder) not in sys.path:
            sys.path.append(str(folder))
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        raise ControllerError(f"controller {ref!r}: no module named {exc.name!r}") from None
    except Exception as exc:
        raise ControllerError(
            f"controller {ref!r}: module {module} failed to import: {exc}"
        ) from None


def controller_class(ref: str, vehicle: str, search: tuple[Path, ...] = ()) -> type:
    """The class a `pkg.module:Class` or `path/to/file.py:Class` reference names, checked.

    search: folders appended to the import path for a module reference (the current
    folder and the scenario's). The class must have `vehicle` equal to "quad" or "ugv"
    as asked, a `step` method, and accept `Class(scenario, params)`.
    """
    if not isinstance(ref, str) or ref.count(":") != 1:
        raise ControllerError(f"controller {ref!r}: expected 'pkg.module:Class'")
    module, name = ref.split(":")
    if not module or not name:
        raise ControllerError(f"controller {ref!r}: expected 'pkg.module:Class'")
    mod = _import_module(ref, module, search)
    cls = getattr(mod, name, None)
    if cls is None:
        raise ControllerError(f"controller {ref!r}: module {module} has no {name!r}")
    if not inspect.isclass(cls):
        raise ControllerError(f"controller {ref!r}: {name} is not a class")
    kind = getattr(cls, "vehicle", None)
    if kind != vehicle:
        raise ControllerError(
            f"controller {ref!r}: class attribute vehicle is {kind!r}, expected {vehicle!r}"
        )
    if not callable(getattr(cls, "step", None)):
        raise ControllerError(f"controller {ref!r}: no step(inp) method")
    try:
        inspect.signature(cls).bind(None, {})
    except (TypeError, ValueError):
        raise ControllerError(
            f"controller {ref!r}: must be constructible as {name}(scenario, params)"
        ) from None
    return cls


def build_controllers(scenario: Any) -> tuple[Any, Any]:
    """(quadrotor, UGV) controller objects of a scenario, each built as Class(scenario, params)."""
    spec = scenario.controller
    out = []
    for vehicle, ref, params in (
        ("quad", spec.quad, spec.quad_params),
        ("ugv", spec.ugv, spec.ugv_params),
    ):
        cls = controller_class(ref, vehicle, spec.search_path)
        try:
            out.append(cls(scenario, dict(params)))
        except Exception as exc:
            raise ControllerError(f"controller {ref!r}: construction failed: {exc}") from None
    return out[0], out[1]


def add_controller_arguments(p: argparse.ArgumentParser) -> None:
    """--quad-controller and --ugv-controller (`tandem run` and the process subcommands)."""
    p.add_argument("--quad-controller", metavar="PKG.MODULE:CLASS",
                   help="the quadrotor's controller instead of the scenario's")  # fmt: skip
    p.add_argument("--ugv-controller", metavar="PKG.MODULE:CLASS",
                   help="the UGV's controller instead of the scenario's")  # fmt: skip
