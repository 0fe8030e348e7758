"""Delay-aware designs resolved once per machine: a cache in the user's cache folder.

A scenario with `[design] method = "delay-aware"` needs an optimization
(`tandem.analysis.delay_design.delay_aware_design`, 2–3 s on a quiet machine) when it is
loaded, and every SITL process loads its scenario (six start at once on two cores).
The result is deterministic (the optimizer's work is fixed), so it is computed once and
kept as JSON under

    $XDG_CACHE_HOME/tandem/designs/<key>.json     (default ~/.cache/tandem/designs/)

where <key> is the SHA-256 of every input, as canonical JSON (`design_inputs`): τ, the
robustness and objective, the start, the optimizer's settings (restarts, iterations,
rescale), the wander model's inputs (noise, gusts, drag, control period, attitude filter,
g), `CACHE_VERSION`, numpy's version and a digest of the source of the modules the result
depends on (`CODE_MODULES`: a change of the optimizer or of the analysis it calls is a new
key without anyone remembering to bump a constant).

- The folder (and `tandem/` above it) is created with mode 0700; entries are written
  atomically (a temporary file in the same folder, fsync, `os.replace`), mode 0600.
- Processes that miss at the same time serialize on an advisory lock (`fcntl.flock` on
  `<key>.lock`): the first computes and writes, the others wait and read its entry, so
  six processes starting together run one optimization, and all use the same K.
- An entry that cannot be read, is not JSON, has another key or a malformed K is
  ignored (a warning) and rewritten.
- A folder that cannot be created or written (a read-only home) is not an error: the
  design is computed in the process (a warning), as without a cache.

Under docker compose each container has its own file system: without a shared volume
for the cache (XDG_CACHE_HOME on one), each container computes the same K itself (the
same result: the optimizer is deterministic), which costs the optimization's time at
every container's start. `tandem design --delay S --out K.json` and `method = "given"`
avoid it altogether.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import importlib.util
import json
import logging
import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np

__all__ = [
    "CACHE_VERSION",
    "CODE_MODULES",
    "OPTIMIZER_SETTINGS",
    "CachedDesign",
    "cache_folder",
    "design_inputs",
    "design_key",
    "resolve_design",
]

log = logging.getLogger(__name__)

# The entry's format; bump when the record written here changes meaning.
CACHE_VERSION = 1
# The optimizer's settings a scenario's design runs with (those of `tandem design`).
OPTIMIZER_SETTINGS = {"restarts": 1, "iterations": 25, "rescale": True}
# Modules whose source the design depends on (their digest is part of the key).
CODE_MODULES = (
    "tandem.analysis.delay_design",
    "tandem.analysis.wander",
    "tandem.analysis.margin",
    "tandem.analysis.roots",
    "tandem.vehicles.joint",
    "tandem.vehicles.design",
    "tandem.vehicles.wind",
)


@dataclasses.dataclass(frozen=True)
class CachedDesign:
    """One resolved design: K (2×4) and its figures; source "cache" or "computed"."""

    K: np.ndarray
    margin_s: float
    rightmost_per_s: float
    predicted_wander_m: float | None
    objective_value: float | None
    wall_time_s: float
    start: str
    key: str
    source: str


def cache_folder() -> Path:
    """$XDG_CACHE_HOME/tandem/designs (a relative or empty XDG_CACHE_HOME is ignored, as the
    XDG spec says), else ~/.cache/tandem/designs."""
    base = os.environ.get("XDG_CACHE_HOME", "")
    root = Path(base) if base and Path(base).is_absolute() else Path.home() / ".cache"
    return root / "tandem" / "designs"


@functools.cache
def _code_digest() -> str:
    """SHA-256 over the source of CODE_MODULES (read once per process)."""
    h = hashlib.sha256()
    for name in CODE_MODULES:
        spec = importlib.util.find_spec(name)
        origin = None if spec is None else spec.origin
        h.update(name.encode() + b"\0")
        if origin and os.path.exists(origin):
            h.update(Path(origin).read_bytes())
    return h.hexdigest()


def _jsonable(v):
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return {f.name: _jsonable(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, complex):
        return [v.real, v.imag]
    if isinstance(v, float | int | str | bool) or v is None:
        return v
    raise TypeError(f"not a design input: {v!r}")


def design_inputs(spec, model) -> dict:
    """Every input of the design (JSON-ready): `spec` a `DelayAwareSpec`, `model` the
    `WanderModel` of the scenario."""
    return {
        "format": CACHE_VERSION,
        "code": _code_digest(),
        "numpy": np.__version__,
        "tau_s": float(spec.delay_s),
        "robustness": float(spec.robustness),
        "objective": spec.objective,
        "start": spec.start_dict(),
        "optimizer": dict(OPTIMIZER_SETTINGS),
        "wander_model": _jsonable(model),
    }


def design_key(inputs: dict) -> str:
    """SHA-256 of the inputs as canonical JSON (sorted keys, floats by repr)."""
    text = json.dumps(inputs, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def _start_gain(spec) -> tuple[str, np.ndarray]:
    from tandem.vehicles.design import lqr_design, place_design

    if spec.start_method == "place":
        return "place", place_design(spec.start_poles).gain
    kw = {}
    if spec.start_q_diag is not None:
        kw["q_diag"] = spec.start_q_diag
    if spec.start_r_diag is not None:
        kw["r_diag"] = spec.start_r_diag
    label = "default LQR" if not kw else "LQR"
    return label, lqr_design(**kw).gain


def _compute(spec, model, key: str) -> CachedDesign:
    from tandem.analysis.delay_design import delay_aware_design

    label, K0 = _start_gain(spec)
    t0 = time.perf_counter()
    r = delay_aware_design(spec.delay_s, spec.robustness, spec.objective, [(label, K0)],
                           wander_model=model, **OPTIMIZER_SETTINGS)  # fmt: skip
    wall = time.perf_counter() - t0
    objective = r.objective_value if math.isfinite(r.objective_value) else None
    return CachedDesign(
        K=np.array(r.K, dtype=float),
        margin_s=float(r.margin_s),
        rightmost_per_s=float(r.rightmost_per_s),
        predicted_wander_m=None if r.wander is None else float(r.wander.rms_m),
        objective_value=objective,
        wall_time_s=wall,
        start=r.start,
        key=key,
        source="computed",
    )


def _entry(d: CachedDesign, inputs: dict) -> dict:
    return {
        "key": d.key,
        "inputs": inputs,
        "K": [[float(v) for v in row] for row in d.K],
        "margin_s": d.margin_s,
        "rightmost_per_s": d.rightmost_per_s,
        "predicted_wander_m": d.predicted_wander_m,
        "objective_value": d.objective_value,
        "wall_time_s": d.wall_time_s,
        "start": d.start,
    }


def _number_or_none(v) -> float | None:
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ValueError(f"not a finite number: {v!r}")
    return float(v)


def _read(path: Path, key: str) -> CachedDesign | None:
    """The entry at path, or None (missing, or broken: a warning)."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError) as exc:
        log.warning("design cache %s: cannot read (%s): recomputing", path, exc)
        return None
    try:
        raw = json.loads(text)
        if not isinstance(raw, dict) or raw.get("key") != key:
            raise ValueError("another key")
        K = np.asarray(raw["K"], dtype=float)
        if K.shape != (2, 4) or not np.all(np.isfinite(K)):
            raise ValueError("K is not a finite 2×4 matrix")
        margin = _number_or_none(raw["margin_s"])
        rightmost = _number_or_none(raw["rightmost_per_s"])
        if margin is None or rightmost is None:
            raise ValueError("no margin or rightmost root")
        return CachedDesign(
            K=K,
            margin_s=margin,
            rightmost_per_s=rightmost,
            predicted_wander_m=_number_or_none(raw.get("predicted_wander_m")),
            objective_value=_number_or_none(raw.get("objective_value")),
            wall_time_s=_number_or_none(raw.get("wall_time_s")) or 0.0,
            start=str(raw.get("start", "")),
            key=key,
            source="cache",
        )
    except (ValueError, TypeError, KeyError) as exc:
        log.warning("design cache %s: broken entry (%s): recomputing", path, exc)
        return None


def _write(folder: Path, path: Path, entry: dict) -> None:
    fd, tmp = tempfile.mkstemp(prefix=".", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(entry, f, indent=1, allow_nan=False)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _make_folder(folder: Path) -> None:
    """Create folder and its `tandem` parent with mode 0700 (existing ones are left)."""
    for d in (folder.parent, folder):
        if not d.is_dir():
            d.parent.mkdir(parents=True, exist_ok=True)
            with contextlib.suppress(FileExistsError):
                d.mkdir(mode=0o700)
                os.chmod(d, 0o700)  # mkdir's mode is masked by the umask


@contextlib.contextmanager
def _locked(lock_path: Path):
    """An exclusive advisory lock on lock_path for the block (none where fcntl is missing)."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock, at worst two processes compute
        yield
        return
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing releases the lock


def resolve_design(spec, model, *, folder: Path | None = None) -> CachedDesign:
    """The delay-aware design of `spec` (`DelayAwareSpec`) under `model` (`WanderModel`):
    from the cache when an entry with the same key is there, else computed (under the
    key's lock) and written. Raises `tandem.analysis.errors.AnalysisError` from the
    optimizer (no feasible design) and DesignError from a bad start."""
    inputs = design_inputs(spec, model)
    key = design_key(inputs)
    folder = cache_folder() if folder is None else folder
    path = folder / f"{key}.json"
    found = _read(path, key)
    if found is not None:
        return found
    try:
        _make_folder(folder)
        lock = _locked(folder / f"{key}.lock")
        lock.__enter__()
    except OSError as exc:
        log.warning("design cache %s: unusable (%s): designing without a cache", folder, exc)
        return _compute(spec, model, key)
    try:
        found = _read(path, key)  # another process may have written it while we waited
        if found is not None:
            return found
        d = _compute(spec, model, key)
        try:
            _write(folder, path, _entry(d, inputs))
        except OSError as exc:
            log.warning("design cache %s: cannot write (%s)", path, exc)
        else:
            log.info("delay-aware design at τ = %g s: %.2f s, cached in %s",
                     spec.delay_s, d.wall_time_s, path)  # fmt: skip
        return d
    finally:
        lock.__exit__(None, None, None)
