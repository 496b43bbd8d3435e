"""The Rerun recording of a run: timelines of every signal, the road scene, the plans, a layout.

One recording per run, whichever processes log to it: every process opens a
:class:`rerun.RecordingStream` with the application id :data:`RECORDING_APP_ID` and the *same*
recording id (``open_recording``). Streamed to one viewer (``spawn``/``connect_url``) the parts
land in one recording at once; saved to files, each process writes its own part file and
``merge_rrd_parts`` joins them with rerun's own ``rerun rrd merge`` into one ``.rrd``.

Timelines (every row carries all three):

- ``sim_time``: a duration, the plant tick times its period (from the ``time_s`` column; a
  contract name);
- ``tick``: the plant tick, a sequence;
- ``s_mm``: the distance along the road in millimetres, a sequence. Rerun timelines are
  integer sequences, durations or timestamps (no float timeline), so s is rounded to 1 mm.
  Select it in the time panel to plot against s as the paper does.

Entities carry their unit in their last path element (``vehicle/vx_mps``, ``command/T_1_Nm``,
``follower/lambda``). Angles are in degrees (the paper's figures), the commands in the bus's SI
units. See ``SIGNALS`` and ``DERIVED`` for the full list, ``SCENE_*`` for the 2D scene.

Logging is columnar (``rr.send_columns``, one call per entity per chunk): call ``log_columns``
with whatever columns a process has (any subset of the trace's fields, ``bus_tools.core.trace``,
plus the bus counters) every 100 ms of simulation or once at the end; nothing here is per-row.

Usage analytics: rerun 0.41 has no ``RERUN_ANALYTICS`` switch; its analytics pipeline (in the
viewer) is off when the user config says ``analytics_enabled: false`` (``rerun analytics
disable``) or when ``CI`` is set. ``disable_analytics`` makes sure of the former before anything
is spawned or connected (and sets ``RERUN_ANALYTICS=0`` as well, for newer versions).
"""

from __future__ import annotations

import atexit
import json
import logging
import math
import os
import shutil
import subprocess
import sys
import threading
import warnings
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb

from ..core.tick import TICK_S

log = logging.getLogger(__name__)

RECORDING_APP_ID = "moose_hil"
"""Application id of every part of a run's recording."""
SIM_TIME = "sim_time"
"""Duration timeline: plant tick x tick period (contract name)."""
TICK = "tick"
"""Sequence timeline: the plant tick."""
S_MM = "s_mm"
"""Sequence timeline: distance along the road, millimetres."""

CAR_LENGTH_M = 4.7
CAR_WIDTH_M = 1.9
SCENE_DECIMATION_S = 0.02
"""The scene (car footprint, trail, moose) is logged every 20 ms of simulation."""
TRAIL_MAX_POINTS = 5000
MOOSE_DEPTH_M = 2.0
"""Drawn size of the moose across the road (its span along the road is the scenario's)."""
PLAN_HORIZON_M = 30.0

SCENE_ROOT = "scene"
SCENE_CAR = "scene/car/footprint"
SCENE_TRAIL = "scene/car/trail"
SCENE_MOOSE = "scene/moose"
SCENE_DRIVABLE_RIGHT = "scene/drivable/right"
SCENE_PLAN_LATEST = "scene/plan/latest"
SCENE_PLAN_FIRST = "scene/plan/first"

_DEG = 180.0 / math.pi
_WHEEL_COLORS = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40))
_GREY = (150, 150, 150)
_BLUE = (80, 150, 230)


@dataclass(frozen=True)
class Signal:
    entity: str
    """Entity path, unit last."""
    scale: float = 1.0
    """Multiplier from the column's SI value to the logged unit."""
    name: str | None = None
    """Legend name."""
    color: tuple[int, int, int] | None = None
    wrap_360: bool = False
    """Angles near 180 deg (theta_s): logged modulo 360 so braking does not jump +-180."""


def _wheels(column: str, entity: str, scale: float = 1.0, name: str = "") -> dict[str, Signal]:
    return {column.format(i=i): Signal(entity.format(i=i), scale, f"{name}{i}",
                                       _WHEEL_COLORS[i - 1]) for i in range(1, 5)}


SIGNALS: dict[str, Signal] = {
    "s": Signal("vehicle/s_m", name="s"),
    "e": Signal("vehicle/e_m", name="e"),
    "dpsi": Signal("vehicle/dpsi_deg", _DEG, "dpsi"),
    "vx": Signal("vehicle/vx_mps", name="vx"),
    "vy": Signal("vehicle/vy_mps", name="vy"),
    "r": Signal("vehicle/r_degps", _DEG, "r"),
    "delta": Signal("vehicle/delta_deg", _DEG, "delta", _BLUE),
    **_wheels("omega_{i}", "vehicle/omega_{i}_radps", name="omega_"),
    **_wheels("alpha_{i}", "vehicle/alpha_{i}_deg", _DEG, "alpha_"),
    **_wheels("Fz_{i}", "vehicle/Fz_{i}_N", name="Fz_"),
    "vx_dot": Signal("vehicle/vx_dot_mps2", name="vx_dot"),
    "vy_dot": Signal("vehicle/vy_dot_mps2", name="vy_dot"),
    "steer_rate": Signal("command/steer_rate_radps", name="steer rate"),
    **_wheels("T_{i}", "command/T_{i}_Nm", name="T_"),
    "av_ref": Signal("reference/av_mps2", name="av reference", color=_GREY),
    "a_perp_ref": Signal("reference/a_perp_mps2", name="a_perp reference", color=_GREY),
    "sigma_ref": Signal("reference/sigma_deg", _DEG, "sigma reference", _GREY),
    "theta_s": Signal("reference/theta_s_deg", _DEG, "theta_s reference", _GREY, wrap_360=True),
    "lambda": Signal("follower/lambda", name="lambda", color=(44, 160, 44)),
    "mz_des": Signal("follower/mz_des_Nm", name="Mz desired", color=_GREY),
    "mz_est": Signal("follower/mz_est_Nm", name="Mz estimate", color=_BLUE),
    "alpha_star_r": Signal("follower/alpha_star_r_deg", _DEG, "alpha* rear", (120, 120, 120)),
    "alpha_des_r": Signal("follower/alpha_des_r_deg", _DEG, "alpha_des rear", (200, 200, 200)),
    "alpha_des_1": Signal("follower/alpha_des_1_deg", _DEG, "alpha_des 1", (120, 180, 230)),
    "alpha_des_2": Signal("follower/alpha_des_2_deg", _DEG, "alpha_des 2", (255, 190, 120)),
    "plan_id": Signal("planner/active_plan_id", name="active plan"),
    "obstacle_edge": Signal("perception/obstacle_edge_m", name="obstacle edge (observed)"),
    "latency_us": Signal("bus/latency_us", name="latency tick -> command"),
    "rejected": Signal("bus/rejected_frames", name="rejected frames"),
    "frames_received": Signal("bus/frames_received", name="frames received"),
    "command_timeouts": Signal("bus/command_timeouts", name="command timeouts"),
    "tick_jitter_us": Signal("bus/tick_jitter_us", name="plant tick jitter"),
    **{f"rate_{m}_hz": Signal(f"bus/rate/{m}_hz", name=f"{m} frames per second")
       for m in ("ECU_COMMAND", "ECU_REFERENCE", "ECU_PLAN_DIAG", "ECU_STATUS")},
}
"""Column name -> entity. Columns not listed are logged under ``extra/<name>``."""

APPLIED_ENTITIES = {"steer_rate": "actuator/steer_rate_radps",
                    **{f"T_{i}": f"actuator/T_{i}_Nm" for i in range(1, 5)}}
"""Where the plant logs the inputs it applied (``log_columns(..., applied_inputs=True)``)."""

DERIVED: dict[str, Signal] = {
    "speed_mps": Signal("vehicle/speed_mps", name="v", color=_BLUE),
    "speed_kmh": Signal("vehicle/speed_kmh", name="v (km/h)", color=_BLUE),
    "body_slip": Signal("vehicle/body_slip_deg", _DEG, "body slip", _BLUE),
    "av": Signal("vehicle/av_mps2", name="av (vehicle)", color=_BLUE),
    "a_perp": Signal("vehicle/a_perp_mps2", name="a_perp (vehicle)", color=_BLUE),
    "sigma": Signal("vehicle/sigma_deg", _DEG, "sigma (vehicle)", _BLUE),
    "theta_s": Signal("vehicle/theta_s_deg", _DEG, "theta_s (vehicle)", _BLUE, wrap_360=True),
    "frames_per_s": Signal("bus/frames_per_s", name="frames per second"),
}
"""Signals computed here from the columns (see ``derive_columns``)."""

_NOT_LOGGED = {"tick", "time_s"}


# ---------------------------------------------------------------------------------------------
# analytics and the rerun executable


_analytics_lock = threading.Lock()
_analytics_checked = False


def rerun_executable() -> str:
    """The ``rerun`` CLI of the installed rerun-sdk (the binary bundled in ``rerun_cli``)."""
    try:
        import rerun_cli
        bundled = Path(rerun_cli.__file__).parent / "rerun"
        if bundled.exists():
            return str(bundled)
    except ImportError:  # pragma: no cover - rerun-sdk always ships it
        pass
    beside = Path(sys.executable).parent / "rerun"
    if beside.exists():
        return str(beside)
    found = shutil.which("rerun")
    if found is None:
        raise FileNotFoundError("the rerun CLI was not found (is rerun-sdk installed?)")
    return found


def _analytics_config_path() -> Path:
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "rerun" / "analytics.json"


def disable_analytics() -> bool:
    """Make sure rerun's usage analytics are off for everything this process spawns.

    Sets ``RERUN_ANALYTICS=0`` in the environment (inherited by spawned viewers; not read by
    0.41 but harmless), and when the user's rerun config does not already say
    ``analytics_enabled: false`` runs ``rerun analytics disable`` (the documented opt-out).
    Checked once per process. Returns whether analytics are known to be off.
    """
    global _analytics_checked
    os.environ["RERUN_ANALYTICS"] = "0"
    with _analytics_lock:
        if _analytics_checked:
            return True
        path = _analytics_config_path()
        try:
            enabled = json.loads(path.read_text(encoding="utf-8")).get("analytics_enabled", True)
        except (OSError, ValueError):
            enabled = True
        if enabled:
            try:
                subprocess.run([rerun_executable(), "analytics", "disable"], check=True,
                               capture_output=True, timeout=30,
                               env={**os.environ, "RERUN_ANALYTICS": "0"})
                log.info("rerun analytics disabled (%s)", path)
            except (OSError, subprocess.SubprocessError) as exc:
                log.warning("could not disable rerun analytics: %s", exc)
                return False
        _analytics_checked = True
        return True


# ---------------------------------------------------------------------------------------------
# opening, flushing, closing


@dataclass
class _StreamState:
    """What a recording stream has been sent already (styles) and the scene's running state."""

    styled: set[str] = field(default_factory=set)
    trail: list[np.ndarray] = field(default_factory=list)
    last_scene_time_s: float = -math.inf
    last_frames: tuple[float, float] | None = None  # (time_s, frames_received)
    closed: bool = False
    part: str = ""
    rrd_path: Path | None = None


_STATES: "weakref.WeakKeyDictionary[rr.RecordingStream, _StreamState]" = weakref.WeakKeyDictionary()
_OPEN: list[rr.RecordingStream] = []
_atexit_registered = False


def _state(rec: rr.RecordingStream) -> _StreamState:
    state = _STATES.get(rec)
    if state is None:
        state = _STATES[rec] = _StreamState()
    return state


def part_path(rrd_path: str | Path, part: str) -> Path:
    """The part file of ``part`` next to ``rrd_path``: ``run.rrd`` -> ``run.plant.rrd``."""
    path = Path(rrd_path)
    return path.with_name(f"{path.stem}.{part}{path.suffix or '.rrd'}")


def spawn_viewer(port: int = 9876, *, memory_limit: str = "75%") -> str:
    """Spawn a native Rerun viewer (analytics off) listening on ``port``; returns its gRPC URL.

    The processes of a run then each ``open_recording(..., connect_url=url)``.
    """
    disable_analytics()
    rr.spawn(port=port, connect=False, memory_limit=memory_limit, hide_welcome_screen=True)
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    log.info("spawned a rerun viewer at %s", url)
    return url


def open_recording(recording_id: str, *, rrd_path: str | Path | None = None, spawn: bool = False,
                   connect_url: str | None = None, part: str,
                   blueprint: rrb.Blueprint | bool = True,
                   close_at_exit: bool = True) -> rr.RecordingStream:
    """A non-global recording stream of ``RECORDING_APP_ID`` / ``recording_id`` for one process.

    Processes that open a stream with the same ``recording_id`` end up in one recording in the
    viewer (and in one file after ``merge_rrd_parts``).

    - ``rrd_path``: save this part to that file (each process its own, e.g. ``part_path``);
    - ``spawn``: spawn a viewer (analytics off) and stream to it;
    - ``connect_url``: stream to a running viewer (``rerun+http://127.0.0.1:9876/proxy``);
    - several may be combined (the stream tees to every sink); none: a buffered stream;
    - ``part``: this process's name (``plant``, ``ecu``): a recording property ``part_<name>``;
    - ``blueprint``: True sends ``default_blueprint()`` with this part; False sends none (let
      one part of a run send it); or a blueprint of your own;
    - ``close_at_exit``: flush and close at interpreter exit (also ``close_recording``).
    """
    disable_analytics()
    rec = rr.RecordingStream(RECORDING_APP_ID, recording_id=recording_id)
    state = _state(rec)
    state.part = part
    bp = default_blueprint() if blueprint is True else (blueprint or None)
    sinks: list[Any] = []
    if rrd_path is not None:
        path = Path(rrd_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        state.rrd_path = path
        sinks.append(rr.FileSink(str(path)))
    url = None
    if spawn:
        url = spawn_viewer()
        sinks.append(rr.GrpcSink(url))
    if connect_url is not None and not (spawn and connect_url == url):
        sinks.append(rr.GrpcSink(connect_url))
    if sinks:
        rec.set_sinks(*sinks, default_blueprint=bp)
    elif bp is not None:
        rec.send_blueprint(bp)
    rec.send_property(f"part_{part}", rr.AnyValues(part=part, pid=os.getpid(),
                                                   sinks=", ".join(type(s).__name__ for s in sinks)
                                                   or "buffered"))
    _OPEN.append(rec)
    if close_at_exit:
        _register_atexit()
    log.info("recording %s part %s opened (%s)", recording_id, part,
             ", ".join(type(s).__name__ for s in sinks) or "buffered")
    return rec


def _register_atexit() -> None:
    global _atexit_registered
    if not _atexit_registered:
        atexit.register(close_all)
        _atexit_registered = True


def flush_recording(rec: rr.RecordingStream | None, timeout_s: float = 5.0) -> bool:
    """Flush what was logged to the sinks; safe on any exit path (never raises)."""
    if rec is None:
        return False
    try:
        if _state(rec).closed:
            return True
        rec.flush(timeout_sec=timeout_s)
        return True
    except Exception as exc:  # a broken sink must not mask the real exit reason
        log.warning("flushing the recording failed: %s", exc)
        return False


def close_recording(rec: rr.RecordingStream | None, timeout_s: float = 5.0) -> bool:
    """Flush and close the stream's sinks (writes the .rrd footer); idempotent, never raises."""
    if rec is None:
        return False
    state = _state(rec)
    if state.closed:
        return True
    ok = flush_recording(rec, timeout_s)
    try:
        rec.disconnect()
    except Exception as exc:
        log.warning("closing the recording failed: %s", exc)
        ok = False
    state.closed = True
    if rec in _OPEN:
        _OPEN.remove(rec)
    log.debug("recording part %s closed", state.part)
    return ok


def close_all() -> None:
    """Close every stream opened by ``open_recording`` (registered with atexit)."""
    for rec in list(_OPEN):
        close_recording(rec)


def merge_rrd_parts(parts: Sequence[str | Path], out: str | Path, *, timeout_s: float = 300.0) -> Path:
    """Merge the part files of one run into one ``.rrd`` with ``rerun rrd merge``.

    Parts that do not exist are skipped (a node that never started); a part cut short by a crash
    (no footer, maybe a torn last message) is merged as far as it reads (``--continue-on-error``).
    """
    existing = [Path(p) for p in parts if Path(p).exists() and Path(p).stat().st_size > 0]
    missing = [str(p) for p in parts if Path(p) not in existing]
    if missing:
        log.warning("recording parts missing or empty, merged without them: %s", missing)
    if not existing:
        raise FileNotFoundError(f"no recording part to merge among {list(map(str, parts))}")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = [rerun_executable(), "rrd", "merge", "--continue-on-error", *map(str, existing),
           "-o", str(out)]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s,
                            env={**os.environ, "RERUN_ANALYTICS": "0"})
    if result.returncode != 0 or not out.exists():
        raise RuntimeError(f"rerun rrd merge failed ({result.returncode}): "
                           f"{result.stderr.strip()[-2000:]}")
    log.info("merged %d recording parts into %s", len(existing), out)
    return out


# ---------------------------------------------------------------------------------------------
# time columns and signals


def _as_columns(columns: Mapping[str, Any]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for name, values in columns.items():
        try:
            array = np.asarray(values, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            log.debug("column %s is not numeric: not logged", name)
            continue
        out[name] = array
    return out


def _index_arrays(cols: Mapping[str, np.ndarray]) -> list[tuple[str, np.ndarray]] | None:
    """The timelines of the rows: sim_time in ns (from time_s, else tick x 1 ms), tick, s_mm."""
    time_s = cols.get("time_s")
    tick = cols.get("tick")
    if time_s is None and tick is not None:
        time_s = tick * TICK_S
    if tick is None and time_s is not None:
        tick = time_s * 1e3
    if time_s is None:
        return None
    out = [(SIM_TIME, np.round(time_s * 1e9).astype(np.int64)),
           (TICK, np.round(tick).astype(np.int64))]
    s = cols.get("s")
    if s is not None and np.all(np.isfinite(s)):
        out.append((S_MM, np.round(s * 1e3).astype(np.int64)))
    return out


def _time_columns(cols: Mapping[str, np.ndarray], n: int) -> list[rr.TimeColumn] | None:
    """``_index_arrays`` as rerun TimeColumns (for ``rr.send_columns``)."""
    arrays = _index_arrays(cols)
    if arrays is None:
        return None
    return [rr.TimeColumn(name, duration=values.astype("timedelta64[ns]")) if name == SIM_TIME
            else rr.TimeColumn(name, sequence=values) for name, values in arrays]


_SCALAR_META = {b"rerun:archetype": b"rerun.archetypes.Scalars",
                b"rerun:component": b"Scalars:scalars",
                b"rerun:component_type": b"rerun.components.Scalar"}


def _scalar_batch(index_arrays: Sequence[tuple[str, np.ndarray]],
                  series: Sequence[tuple[str, np.ndarray]]) -> pa.RecordBatch:
    """One Arrow batch holding every scalar entity of a chunk (one ``send_record_batch``).

    Columns carry rerun's sorbet metadata (entity path, ``Scalars:scalars``), so the chunks are
    exactly what ``rr.send_columns(entity, ..., rr.Scalars.columns(...))`` would produce, at a
    fraction of the Python cost (one call instead of one per entity).
    """
    fields, arrays = [], []
    for name, values in index_arrays:
        kind = pa.duration("ns") if name == SIM_TIME else pa.int64()
        fields.append(pa.field(name, kind, metadata={b"rerun:kind": b"index",
                                                     b"rerun:index_name": name.encode()}))
        arrays.append(pa.array(values, type=kind))
    for entity, values in series:
        path = entity if entity.startswith("/") else f"/{entity}"
        fields.append(pa.field(f"{path}:Scalars:scalars", pa.float64(),
                               metadata={**_SCALAR_META, b"rerun:entity_path": path.encode()}))
        arrays.append(pa.array(np.asarray(values, dtype=np.float64), type=pa.float64()))
    return pa.RecordBatch.from_arrays(arrays, schema=pa.schema(fields))


def _wrap(values: np.ndarray, sig: Signal) -> np.ndarray:
    out = values * sig.scale
    return np.mod(out, 360.0) if sig.wrap_360 else out


def derive_columns(cols: Mapping[str, np.ndarray], state: _StreamState | None = None
                   ) -> dict[str, np.ndarray]:
    """Signals computed from the vehicle columns (SI units, before ``Signal.scale``).

    speed = hypot(vx, vy); body slip = atan2(vy, vx); the centre-of-mass acceleration in the
    body frame a = (vx_dot - r vy, vy_dot + r vx) split along and across the velocity (av,
    a_perp, the planner's inputs); sigma = dpsi + body slip (velocity angle to the path) and
    theta_s = atan2(k^2 a_perp, av) + sigma (21) with k = 1.25, comparable to the reference.
    """
    out: dict[str, np.ndarray] = {}
    vx, vy = cols.get("vx"), cols.get("vy")
    if vx is not None and vy is not None:
        speed = np.hypot(vx, vy)
        out["speed_mps"] = speed
        out["speed_kmh"] = speed * 3.6
        out["body_slip"] = np.arctan2(vy, vx)
        r, vx_dot, vy_dot = cols.get("r"), cols.get("vx_dot"), cols.get("vy_dot")
        if r is not None and vx_dot is not None and vy_dot is not None:
            ax = vx_dot - r * vy
            ay = vy_dot + r * vx
            safe = np.where(speed > 1e-3, speed, np.nan)
            av = (vx * ax + vy * ay) / safe
            a_perp = (vx * ay - vy * ax) / safe
            out["av"], out["a_perp"] = av, a_perp
            dpsi = cols.get("dpsi")
            if dpsi is not None:
                sigma = dpsi + out["body_slip"]
                out["sigma"] = sigma
                out["theta_s"] = np.arctan2(1.25 ** 2 * a_perp, av) + sigma
    frames, time_s = cols.get("frames_received"), cols.get("time_s")
    if frames is not None and time_s is not None and len(frames) > 0:
        prev_t, prev_f = (state.last_frames if state is not None and state.last_frames
                          else (time_s[0], frames[0]))
        t_all = np.concatenate([[prev_t], time_s])
        f_all = np.concatenate([[prev_f], frames])
        dt = np.diff(t_all)
        rate = np.where(dt > 0, np.diff(f_all) / np.where(dt > 0, dt, 1.0), np.nan)
        out["frames_per_s"] = rate
        if state is not None:
            state.last_frames = (float(time_s[-1]), float(frames[-1]))
    return out


def _style(rec: rr.RecordingStream, state: _StreamState, entity: str, sig: Signal,
           points: bool = False) -> None:
    if entity in state.styled:
        return
    state.styled.add(entity)
    kwargs: dict[str, Any] = {"names": sig.name or entity.rsplit("/", 1)[-1]}
    if sig.color is not None:
        kwargs["colors"] = [sig.color]
    if points:
        rec.log(entity, rr.SeriesPoints(**kwargs, marker_sizes=[3.0]), static=True)
    else:
        rec.log(entity, rr.SeriesLines(**kwargs, widths=[1.5]), static=True)


def _send_scalars(rec, entity: str, indexes, values: np.ndarray) -> None:
    rec.send_columns(entity, indexes=indexes, columns=rr.Scalars.columns(scalars=values))


def log_columns(rec: rr.RecordingStream, columns: Mapping[str, Any], *,
                applied_inputs: bool = False, derived: bool = True) -> list[str]:
    """Log a chunk of per-tick columns (any subset of them) as scalars, columnar.

    ``columns`` needs ``time_s`` or ``tick`` (the timelines); ``s`` adds the ``s_mm``
    timeline. Every other present column is logged to its ``SIGNALS`` entity (unknown numeric
    columns to ``extra/<name>``), plus the ``DERIVED`` signals that the columns allow.
    ``applied_inputs``: steer_rate and T_1..4 are what the plant applied (``actuator/...``)
    rather than the ECU's commands (``command/...``). Returns the entity paths logged.
    """
    cols = _as_columns(columns)
    lengths = {len(v) for v in cols.values()}
    if not cols or lengths == {0}:
        return []
    if len(lengths) != 1:
        raise ValueError(f"columns of different lengths: "
                         f"{ {k: len(v) for k, v in cols.items()} }")
    lengths.pop()
    if "time_s" not in cols and "tick" in cols:
        cols["time_s"] = cols["tick"] * TICK_S
    index_arrays = _index_arrays(cols)
    if index_arrays is None:
        raise ValueError("log_columns needs a time_s or tick column for the timelines")
    state = _state(rec)
    series: list[tuple[str, np.ndarray]] = []
    for name, values in cols.items():
        if name in _NOT_LOGGED:
            continue
        sig = SIGNALS.get(name)
        if sig is None:
            sig = Signal(f"extra/{name}", name=name)
        elif applied_inputs and name in APPLIED_ENTITIES:
            sig = Signal(APPLIED_ENTITIES[name], sig.scale, f"{sig.name} (applied)", sig.color)
        _style(rec, state, sig.entity, sig)
        series.append((sig.entity, _wrap(values, sig)))
    if derived:
        for name, values in derive_columns(cols, state).items():
            sig = DERIVED[name]
            _style(rec, state, sig.entity, sig)
            series.append((sig.entity, _wrap(values, sig)))
    if series:
        rr.send_record_batch(_scalar_batch(index_arrays, series), recording=rec,
                             index=[name for name, _ in index_arrays])
    logged = [entity for entity, _ in series]
    rec.flush(timeout_sec=0.0)  # start writing now (a later crash loses little), do not wait
    return logged


# ---------------------------------------------------------------------------------------------
# the road in world coordinates


class RoadGeometry:
    """The road's centre line integrated from the piecewise-constant curvature.

    World frame: X along the road at s = 0, Y to the left; heading psi(s) = int kappa ds.
    A road-aligned point (s, e) is at centre(s) + e * (-sin psi, cos psi).
    """

    def __init__(self, scenario, s_min: float = -10.0, s_max: float | None = None,
                 ds: float = 0.05) -> None:
        self.scenario = scenario
        if s_max is None:
            s_max = float(scenario.end_s_m) + PLAN_HORIZON_M + 10.0
        # grid through s = 0 and every curvature change, so each interval has one kappa
        breaks = sorted({0.0, *(float(c.from_s_m) for c in scenario.curvature
                                if s_min < c.from_s_m < s_max)})
        grid = [np.arange(s_min, breaks[0], ds)]
        for lo, hi in zip(breaks, [*breaks[1:], s_max]):
            grid.append(np.arange(lo, hi, ds))
        self.s = np.unique(np.concatenate([*grid, [s_max]]))
        h = np.diff(self.s)
        kappa = np.array([scenario.kappa_at(max(x, 0.0)) for x in self.s[:-1] + h / 2])
        # exact arcs of constant curvature, anchored at s = 0
        i0 = int(np.argmin(np.abs(self.s)))
        psi = np.concatenate([[0.0], np.cumsum(kappa * h)])
        psi -= psi[i0]
        p0, p1 = psi[:-1], psi[1:]
        straight = np.abs(kappa) < 1e-12
        k = np.where(straight, 1.0, kappa)
        dx = np.where(straight, h * np.cos(p0), (np.sin(p1) - np.sin(p0)) / k)
        dy = np.where(straight, h * np.sin(p0), (np.cos(p0) - np.cos(p1)) / k)
        x = np.concatenate([[0.0], np.cumsum(dx)])
        y = np.concatenate([[0.0], np.cumsum(dy)])
        self.psi, self.x, self.y = psi, x - x[i0], y - y[i0]

    def heading(self, s) -> np.ndarray:
        return np.interp(s, self.s, self.psi)

    def to_world(self, s, e) -> tuple[np.ndarray, np.ndarray]:
        """World X, Y of road-aligned (s, e) (arrays broadcast)."""
        s = np.asarray(s, dtype=float)
        e = np.asarray(e, dtype=float)
        psi = np.interp(s, self.s, self.psi)
        x = np.interp(s, self.s, self.x) - e * np.sin(psi)
        y = np.interp(s, self.s, self.y) + e * np.cos(psi)
        return x, y

    def line(self, s_from: float, s_to: float, e: float | np.ndarray, step: float = 0.5
             ) -> np.ndarray:
        """Points (N, 2) of the line at lateral offset ``e`` from ``s_from`` to ``s_to``."""
        s = np.arange(s_from, s_to + 1e-9, step)
        if s[-1] < s_to:
            s = np.append(s, s_to)
        x, y = self.to_world(s, e)
        return np.column_stack([x, y])

    def footprint(self, s: float, e: float, dpsi: float, length: float = CAR_LENGTH_M,
                  width: float = CAR_WIDTH_M) -> np.ndarray:
        """Closed polygon (5, 2) of a box centred at (s, e), heading psi(s) + dpsi."""
        (x,), (y,) = self.to_world([s], [e])
        yaw = float(self.heading(s)) + dpsi
        c, si = math.cos(yaw), math.sin(yaw)
        hl, hw = 0.5 * length, 0.5 * width
        local = np.array([[hl, hw], [hl, -hw], [-hl, -hw], [-hl, hw], [hl, hw]])
        return np.column_stack([x + local[:, 0] * c - local[:, 1] * si,
                                y + local[:, 0] * si + local[:, 1] * c])

    def region(self, s_from: float, s_to: float, e_low: float, e_high: float,
               step: float = 0.25) -> np.ndarray:
        """Closed outline (N, 2) of the road-aligned region s in [s_from, s_to], e in [lo, hi]."""
        lower = self.line(s_from, s_to, e_low, step)
        upper = self.line(s_from, s_to, e_high, step)[::-1]
        return np.vstack([lower, upper, lower[:1]])


def _scene(points: np.ndarray) -> np.ndarray:
    """World (X, Y) -> the 2D view's frame (image convention, y down): (X, -Y), float32."""
    out = np.asarray(points, dtype=np.float32).copy()
    out[..., 1] *= -1.0
    return out


def _geometry(rec: rr.RecordingStream | None, scenario) -> RoadGeometry:
    cache = _GEOMETRY_CACHE.get(id(scenario))
    if cache is None or cache.scenario is not scenario:
        cache = RoadGeometry(scenario)
        _GEOMETRY_CACHE[id(scenario)] = cache
    return cache


_GEOMETRY_CACHE: dict[int, RoadGeometry] = {}


def scene_bounds(scenario, margin_m: float = 4.0) -> tuple[tuple[float, float], tuple[float, float]]:
    """(x_range, y_range) of the road from s = -5 m to its end in the 2D view's frame."""
    geo = _geometry(None, scenario)
    w = scenario.road_half_width_m + CAR_WIDTH_M / 2
    pts = np.vstack([geo.line(-5.0, scenario.end_s_m, w), geo.line(-5.0, scenario.end_s_m, -w)])
    pts = _scene(pts)
    lo, hi = pts.min(axis=0) - margin_m, pts.max(axis=0) + margin_m
    return (float(lo[0]), float(hi[0])), (float(lo[1]), float(hi[1]))


def log_scene_static(rec: rr.RecordingStream, scenario) -> None:
    """The road in world coordinates (static): centre line, edges, drivable limits, marks.

    ``scene/road/centre``, ``scene/road/edge_left|right`` (the car's body limits:
    +-(half width + car half width)), ``scene/drivable/left`` (emax, the centre of mass's
    limit), ``scene/drivable/right_road`` (-w), ``scene/road/marks`` (every 10 m, labelled),
    ``scene/obstacle/span`` (where the moose stands along the road). The frame: X along the
    road at s = 0, Y to the left, drawn with Y up (logged as (X, -Y) in the 2D view's y-down
    image frame). Units: metres.
    """
    geo = _geometry(rec, scenario)
    s_end = float(scenario.end_s_m) + PLAN_HORIZON_M
    w = float(scenario.road_half_width_m)
    body = w + CAR_WIDTH_M / 2
    rec.log("scene/road/centre", rr.LineStrips2D([_scene(geo.line(-5.0, s_end, 0.0))],
                                                 colors=[(120, 120, 120)],
                                                 radii=rr.components.Radius.ui_points(0.5),
                                                 draw_order=1.0), static=True)
    rec.log("scene/road/edges", rr.LineStrips2D(
        [_scene(geo.line(-5.0, s_end, body)), _scene(geo.line(-5.0, s_end, -body))],
        colors=[(60, 60, 60)], radii=rr.components.Radius.ui_points(1.5),
        labels=["road edge", "road edge"], show_labels=False, draw_order=2.0), static=True)
    rec.log("scene/drivable/left", rr.LineStrips2D(
        [_scene(geo.line(-5.0, s_end, w))], colors=[(46, 160, 67)],
        radii=rr.components.Radius.ui_points(1.0), labels=["emax"], show_labels=False,
        draw_order=3.0), static=True)
    marks = np.arange(0.0, s_end + 1e-9, 10.0)
    mx, my = geo.to_world(marks, np.full_like(marks, -body - 0.6))
    rec.log("scene/road/marks", rr.Points2D(_scene(np.column_stack([mx, my])),
                                            labels=[f"s = {m:.0f} m" for m in marks],
                                            colors=[(90, 90, 90)],
                                            radii=rr.components.Radius.ui_points(2.0)),
            static=True)
    ticks = [_scene(np.vstack(geo.to_world([m, m], [-body, body])).T) for m in marks]
    rec.log("scene/road/ticks", rr.LineStrips2D(ticks, colors=[(200, 200, 200)],
                                                radii=rr.components.Radius.ui_points(0.5),
                                                draw_order=0.5), static=True)
    obstacle = scenario.obstacle
    if obstacle is not None:
        rec.log("scene/obstacle/span", rr.LineStrips2D(
            [_scene(geo.region(obstacle.from_s_m, obstacle.to_s_m, -body, body))],
            colors=[(230, 180, 180)], radii=rr.components.Radius.ui_points(0.5),
            draw_order=0.8), static=True)
    rec.log(SCENE_TRAIL, rr.LineStrips2D.from_fields(colors=[(0, 200, 255)],
                                                     radii=rr.components.Radius.ui_points(1.5),
                                                     draw_order=14.0), static=True)
    rec.log(SCENE_CAR, rr.LineStrips2D.from_fields(colors=[(90, 160, 255)],
                                                   radii=rr.components.Radius.ui_points(2.5),
                                                   draw_order=20.0), static=True)
    rec.log(SCENE_MOOSE, rr.LineStrips2D.from_fields(colors=[(215, 140, 60)],
                                                     radii=rr.components.Radius.ui_points(3.0),
                                                     draw_order=15.0), static=True)
    rec.log(SCENE_DRIVABLE_RIGHT, rr.LineStrips2D.from_fields(
        colors=[(46, 160, 67)], radii=rr.components.Radius.ui_points(1.0), draw_order=3.0),
        static=True)
    rec.log(SCENE_PLAN_LATEST, rr.LineStrips2D.from_fields(
        colors=[(230, 120, 0)], radii=rr.components.Radius.ui_points(1.5), draw_order=12.0),
        static=True)
    rec.log(SCENE_PLAN_FIRST, rr.LineStrips2D.from_fields(
        colors=[(160, 60, 200)], radii=rr.components.Radius.ui_points(1.5), draw_order=11.0),
        static=True)


def _scene_rows(cols: Mapping[str, np.ndarray], state: _StreamState) -> np.ndarray:
    """Indices of the rows at which the scene is logged (every SCENE_DECIMATION_S)."""
    time_s = cols["time_s"]
    picked: list[int] = []
    last = state.last_scene_time_s
    for i, t in enumerate(time_s):
        if t >= last + SCENE_DECIMATION_S - 1e-9:
            picked.append(i)
            last = t
    state.last_scene_time_s = last
    return np.asarray(picked, dtype=int)


def log_scene_columns(rec: rr.RecordingStream, columns: Mapping[str, Any], scenario, *,
                      final: bool = False) -> int:
    """Car footprint and trail, the moose and the drivable area, every 20 ms of the chunk.

    Needs ``s``, ``e``, ``dpsi`` and ``time_s`` (or ``tick``); returns the rows logged (0
    when the columns do not allow a scene). The moose is where the scenario puts it at that
    time (``obstacle.edge_at(t)``): a box over the obstacle's span along the road whose left
    side is the blocked edge minus the car's half width (the constraint is for the centre of
    mass), ``MOOSE_DEPTH_M`` across. ``final``: also log the chunk's last row.
    """
    cols = _as_columns(columns)
    if "time_s" not in cols and "tick" in cols:
        cols["time_s"] = cols["tick"] * TICK_S
    if not all(k in cols for k in ("s", "e", "dpsi", "time_s")) or len(cols["s"]) == 0:
        log.debug("scene not logged: needs s, e, dpsi and time_s")
        return 0
    state = _state(rec)
    rows = _scene_rows(cols, state)
    if final and (len(rows) == 0 or rows[-1] != len(cols["s"]) - 1):
        rows = np.append(rows, len(cols["s"]) - 1)
    if len(rows) == 0:
        return 0
    geo = _geometry(rec, scenario)
    sub = {k: v[rows] for k, v in cols.items()}
    indexes = _time_columns(sub, len(rows))
    s, e, dpsi, t = sub["s"], sub["e"], sub["dpsi"], sub["time_s"]
    if s.max() > geo.s[-1] - 1.0:
        geo = RoadGeometry(scenario, s_max=float(s.max()) + PLAN_HORIZON_M + 10.0)
        _GEOMETRY_CACHE[id(scenario)] = geo
    feet = [_scene(geo.footprint(si, ei, di)) for si, ei, di in zip(s, e, dpsi)]
    rec.send_columns(SCENE_CAR, indexes=indexes,
                     columns=rr.LineStrips2D.columns(strips=feet).partition([1] * len(rows)))
    cx, cy = geo.to_world(s, e)
    trails = []
    for p in _scene(np.column_stack([cx, cy])):
        state.trail.append(p)
        trails.append(np.asarray(state.trail[-TRAIL_MAX_POINTS:], dtype=np.float32))
    trails = [tr if len(tr) > 1 else np.vstack([tr, tr]) for tr in trails]
    rec.send_columns(SCENE_TRAIL, indexes=indexes,
                     columns=rr.LineStrips2D.columns(strips=trails).partition([1] * len(rows)))
    obstacle = scenario.obstacle
    if obstacle is not None:
        w = float(scenario.road_half_width_m)
        moose, right = [], []
        for ti in t:
            edge = float(obstacle.edge_at(ti))
            body_edge = edge - CAR_WIDTH_M / 2
            moose.append(_scene(geo.region(obstacle.from_s_m, obstacle.to_s_m,
                                           body_edge - MOOSE_DEPTH_M, body_edge)))
            emin = max(edge, -w)
            pts = np.vstack([geo.line(-5.0, obstacle.from_s_m, -w),
                             geo.line(obstacle.from_s_m, obstacle.to_s_m, emin, 0.25),
                             geo.line(obstacle.to_s_m, float(scenario.end_s_m) + PLAN_HORIZON_M,
                                      -w)])
            right.append(_scene(pts))
        rec.send_columns(SCENE_MOOSE, indexes=indexes,
                         columns=rr.LineStrips2D.columns(strips=moose).partition([1] * len(rows)))
        rec.send_columns(SCENE_DRIVABLE_RIGHT, indexes=indexes,
                         columns=rr.LineStrips2D.columns(strips=right).partition([1] * len(rows)))
    return len(rows)


# ---------------------------------------------------------------------------------------------
# plans


PLAN_STOPPED_W = 1.05
"""A plan's path is drawn up to its first node with w = v^2 <= this (w_min = 1 m^2/s^2): the
planned stop. Past it the particle model creeps at 1 m/s and turns at will (a kink that means
nothing)."""


def plan_nodes_until_stop(plan) -> int:
    """How many of the plan's nodes lie up to (and including) its planned stop."""
    w = np.asarray(plan.w, float)
    stopped = np.nonzero(w <= PLAN_STOPPED_W)[0]
    return int(stopped[0]) + 1 if len(stopped) else len(w)


def _plan_world(plan, geo: RoadGeometry) -> np.ndarray:
    n = max(plan_nodes_until_stop(plan), 2)
    x, y = geo.to_world(np.asarray(plan.s_nodes, float)[:n], np.asarray(plan.e, float)[:n])
    return _scene(np.column_stack([x, y]))


def _scalar_row(rec, entity: str, time_s: float, s_m: float | None, value: float,
                sig: Signal | None = None, points: bool = False) -> None:
    state = _state(rec)
    _style(rec, state, entity, sig or Signal(entity, name=entity.rsplit("/", 1)[-1]), points)
    cols = {"time_s": np.array([time_s])}
    if s_m is not None and math.isfinite(s_m):
        cols["s"] = np.array([s_m])
    _send_scalars(rec, entity, _time_columns(cols, 1), np.array([float(value)]))


def _set_row_time(rec, time_s: float, s_m: float | None) -> None:
    rec.set_time(SIM_TIME, duration=np.timedelta64(int(round(time_s * 1e9)), "ns"))
    rec.set_time(TICK, sequence=int(round(time_s * 1e3)))
    if s_m is not None and math.isfinite(s_m):
        rec.set_time(S_MM, sequence=int(round(s_m * 1e3)))


def log_plan(rec: rr.RecordingStream, plan, time_s: float, scenario, first: bool = False,
             record=None) -> None:
    """A plan at the time it becomes active (``time_s``; the car at ``plan.start_s_m``).

    The planned path (e over the nodes up to the planned stop, to world XY) at
    ``scene/plan/latest`` (and
    ``scene/plan/first`` when ``first``), kept in the timeline at its time; the plan's numbers
    at ``planner/...``: solve_ms, iterations, mu, objective, plan_id, start_s_m, status (text);
    with its ``record`` (ecu.controller.PlanRecord) also budget_ms, slack_ms (budget - solve
    time), missed (0/1) and, for a missed plan only, missed_ms (a marker at the budget).
    """
    geo = _geometry(rec, scenario)
    if plan.end_s_m > geo.s[-1] - 1.0:
        geo = RoadGeometry(scenario, s_max=plan.end_s_m + 10.0)
        _GEOMETRY_CACHE[id(scenario)] = geo
    start = float(plan.start_s_m)
    strip = _plan_world(plan, geo)
    _set_row_time(rec, time_s, start)
    label = f"plan {plan.plan_id} from s = {start:.0f} m"
    rec.log(SCENE_PLAN_LATEST, rr.LineStrips2D([strip], labels=[label], show_labels=False))
    if first:
        rec.log(SCENE_PLAN_FIRST, rr.LineStrips2D([strip], labels=[f"first {label}"],
                                                  show_labels=False))
    rec.log("planner/status", rr.TextLog(f"plan {plan.plan_id} at s = {start:.1f} m: "
                                         f"{plan.status}, {plan.iterations} iterations, "
                                         f"{plan.solve_s * 1e3:.1f} ms, mu {plan.mu:.4f}",
                                         level="INFO" if plan.success else "WARN"))
    rec.reset_time()
    solve_ms = float(plan.solve_s) * 1e3
    rows = {"solve_ms": solve_ms, "iterations": plan.iterations, "mu": plan.mu,
            "objective": plan.objective, "plan_id": plan.plan_id, "start_s_m": start}
    if record is not None:
        rows.update(budget_ms=record.budget_ms, slack_ms=record.budget_ms - solve_ms,
                    missed=float(bool(record.missed)))
        if record.missed:
            rows["missed_ms"] = max(solve_ms, record.budget_ms)
    _log_planner_rows(rec, time_s, start, rows)


_PLANNER_SIGNALS = {
    "solve_ms": Signal("planner/solve_ms", name="solve time", color=(31, 119, 180)),
    "budget_ms": Signal("planner/budget_ms", name="budget (time to drive 2 m)", color=_GREY),
    "slack_ms": Signal("planner/slack_ms", name="budget - solve time"),
    "missed": Signal("planner/missed", name="missed (1) or not (0)"),
    "missed_ms": Signal("planner/missed_ms", name="missed plan", color=(214, 39, 40)),
    "iterations": Signal("planner/iterations", name="iterations"),
    "mu": Signal("planner/mu", name="mu"),
    "objective": Signal("planner/objective", name="objective"),
    "plan_id": Signal("planner/plan_id", name="plan id"),
    "start_s_m": Signal("planner/start_s_m", name="plan start s"),
}


def _log_planner_rows(rec, time_s: float, s_m: float | None, rows: Mapping[str, float]) -> None:
    for key, value in rows.items():
        if value is None or not math.isfinite(float(value)):
            continue
        sig = _PLANNER_SIGNALS[key]
        _scalar_row(rec, sig.entity, time_s, s_m, float(value), sig,
                    points=key in ("solve_ms", "missed_ms"))


def log_plan_record(rec: rr.RecordingStream, record, time_s: float | None = None) -> None:
    """A plan record that has no plan of its own (late or failed): missed, budget, status."""
    if time_s is None:
        time_s = float(record.triggered_time_s) + float(record.budget_ms) * 1e-3
    start = float(record.start_s_m)
    rows = {"budget_ms": record.budget_ms, "missed": float(bool(record.missed)),
            "start_s_m": start}
    if record.missed:
        rows["missed_ms"] = record.budget_ms
    if record.solve_ms == record.solve_ms:
        rows["solve_ms"] = record.solve_ms
        rows["slack_ms"] = record.budget_ms - record.solve_ms
    _log_planner_rows(rec, time_s, start, rows)
    _set_row_time(rec, time_s, start)
    rec.log("planner/status", rr.TextLog(
        f"plan {record.plan_id} for s = {start:.1f} m: {record.status}"
        f"{' (missed: the previous plan stays in use)' if record.missed else ''}",
        level="WARN"))
    rec.reset_time()


def activation_time_s(columns: Mapping[str, Any], start_s_m: float) -> float | None:
    """Simulation time at which the car first reaches ``start_s_m`` (None: not in the columns)."""
    s = np.asarray(columns.get("s", []), dtype=float)
    t = columns.get("time_s")
    if t is None and "tick" in columns:
        t = np.asarray(columns["tick"], dtype=float) * TICK_S
    if t is None or len(s) == 0:
        return None
    hit = np.nonzero(s >= start_s_m)[0]
    return float(np.asarray(t, dtype=float)[hit[0]]) if len(hit) else None


def log_planning(rec: rr.RecordingStream, plans: Sequence, records: Sequence, scenario,
                 columns: Mapping[str, Any] | None = None, first_plan=None) -> int:
    """Every plan at its activation time and every record without a plan; returns plans logged.

    The activation time is where the columns' ``s`` first reaches the plan's start, or else the
    record's trigger time plus its budget.
    """
    by_id = {r.plan_id: r for r in records if r.plan_id >= 0}
    first_id = first_plan.plan_id if first_plan is not None else (
        plans[0].plan_id if plans else None)
    for plan in plans:
        record = by_id.get(plan.plan_id)
        time_s = activation_time_s(columns, plan.start_s_m) if columns is not None else None
        if time_s is None and record is not None:
            time_s = float(record.triggered_time_s) + float(record.budget_ms) * 1e-3
        if time_s is None:
            log.debug("plan %s has no time: not logged", plan.plan_id)
            continue
        log_plan(rec, plan, time_s, scenario, first=plan.plan_id == first_id, record=record)
    logged_ids = {p.plan_id for p in plans}
    for record in records:
        if record.plan_id not in logged_ids:
            log_plan_record(rec, record)
    return len(plans)


def log_run(rec: rr.RecordingStream, result, *, chunk_s: float = 0.1) -> None:
    """Everything of an in-process ``closed_loop.RunResult``, in chunks of ``chunk_s``."""
    scenario = result.world.scenario
    cols = result.trace.columns()
    log_scene_static(rec, scenario)
    n = len(cols["tick"])
    step = max(int(round(chunk_s * 1e3)), 1)
    for lo in range(0, n, step):
        chunk = {k: v[lo:lo + step] for k, v in cols.items()}
        log_columns(rec, chunk)
        log_scene_columns(rec, chunk, scenario, final=lo + step >= n)
    ctrl = result.controller
    log_planning(rec, ctrl.plans, ctrl.records, scenario, cols, ctrl.first_plan)
    rec.log("summary", rr.TextDocument(json.dumps(result.summary, indent=2, default=str),
                                       media_type="text/markdown"), static=True)


# ---------------------------------------------------------------------------------------------
# the default layout


def _series(name: str, entities: Sequence[str], **kwargs) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(name=name, origin="/", contents=[f"+ /{e}" for e in entities],
                              **kwargs)


def default_blueprint(scenario=None) -> rrb.Blueprint:
    """The scene beside the panels of the paper's figures (Fig. 5-7, 9-10, 12 of Fors 2021).

    Left: the 2D scene (road, drivable area, moose, car, trail, first and latest plan) above
    the planner's time against its budget and the bus. Right, in columns: (speed, theta_s, av,
    a_perp, each vehicle against the grey reference), (body slip, yaw moment desired and
    estimate, lambda), (steering angle, slip angles with the desired ones), (brake torques).
    The time panel starts on ``sim_time``; choose ``s_mm`` to plot against s.
    """
    bounds = None
    if scenario is not None:
        (x0, x1), (y0, y1) = scene_bounds(scenario)
        bounds = rrb.VisualBounds2D(x_range=[x0, x1], y_range=[y0, y1])
    scene = rrb.Spatial2DView(name="scene (world XY, m)", origin=f"/{SCENE_ROOT}",
                              visual_bounds=bounds)
    wheels = [f"vehicle/alpha_{i}_deg" for i in range(1, 5)]
    fig_velocity = rrb.Vertical(
        _series("speed (km/h)", ["vehicle/speed_kmh"]),
        _series("theta_s (deg)", ["reference/theta_s_deg", "vehicle/theta_s_deg"]),
        _series("av (m/s²)", ["reference/av_mps2", "vehicle/av_mps2"]),
        _series("a_perp (m/s²)", ["reference/a_perp_mps2", "vehicle/a_perp_mps2"]),
        name="velocity and accelerations")
    fig_yaw = rrb.Vertical(
        _series("body slip (deg)", ["vehicle/body_slip_deg"]),
        _series("yaw moment (Nm)", ["follower/mz_des_Nm", "follower/mz_est_Nm"]),
        _series("lambda", ["follower/lambda"]),
        name="body slip, yaw moment, lambda")
    fig_angles = rrb.Vertical(
        _series("steering angle (deg)", ["vehicle/delta_deg"]),
        _series("slip angles (deg)", [*wheels, "follower/alpha_des_1_deg",
                                      "follower/alpha_des_2_deg", "follower/alpha_des_r_deg"]),
        name="steering and slip angles")
    fig_brakes = rrb.Vertical(
        _series("brake torques (Nm)", [*(f"command/T_{i}_Nm" for i in range(1, 5)),
                                       *(f"actuator/T_{i}_Nm" for i in range(1, 5))]),
        _series("steering rate (rad/s)", ["command/steer_rate_radps",
                                          "actuator/steer_rate_radps"]),
        row_shares=[3, 1], name="brake torques")
    planner = rrb.Tabs(
        _series("planner time vs budget (ms)", ["planner/solve_ms", "planner/budget_ms",
                                                "planner/missed_ms"]),
        _series("bus", ["bus/latency_us", "bus/rejected_frames", "bus/command_timeouts",
                        "bus/frames_per_s", "bus/tick_jitter_us"]),
        rrb.TextLogView(name="planner status", origin="/planner"),
        name="planner and bus")
    left = rrb.Vertical(scene, planner, row_shares=[3, 2])
    right = rrb.Horizontal(fig_velocity, fig_yaw, fig_angles, fig_brakes)
    return rrb.Blueprint(rrb.Horizontal(left, right, column_shares=[2, 3]),
                         rrb.TimePanel(timeline=SIM_TIME, state="collapsed"),
                         rrb.SelectionPanel(state="collapsed"),
                         rrb.BlueprintPanel(state="collapsed"),
                         auto_views=False, auto_layout=False)


def send_default_blueprint(rec: rr.RecordingStream, scenario=None) -> None:
    """(Re)send the default layout, e.g. with the scenario's bounds once it is known."""
    rec.send_blueprint(default_blueprint(scenario))


# ---------------------------------------------------------------------------------------------
# reading a recording back


def verify_rrd(path: str | Path, *, run_cli: bool = True) -> dict:
    """Read a saved recording back with rerun's own reader (``rerun.chunk.RrdReader``).

    Returns a dict: ``recordings`` [(application_id, recording_id)], ``blueprints`` (count),
    ``has_footer``, ``cli_verified`` (``rerun rrd verify`` passed; footers checked only when
    present), ``timelines`` (sorted names), ``entities`` (sorted paths, leading ``/``),
    ``static_entities``, ``rows`` {entity: rows}, and two query functions:
    ``series(entity, timeline="tick") -> (times, values)`` for scalars (times as int64: ticks,
    millimetres, or nanoseconds for ``sim_time``), and ``component(entity, component,
    timeline="tick") -> (times, [values])`` for anything else (e.g. ``"LineStrips2D:strips"``),
    and ``scalar_at(entity, timeline, at)`` (linear interpolation).
    """
    from rerun.chunk import RrdReader

    path = Path(path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        reader = RrdReader(path)
        recordings = reader.recordings()
        blueprints = reader.blueprints()
        store = reader.stream().collect()
    has_footer = not any("footer" in str(w.message) for w in caught)
    data: dict[str, list[tuple[dict[str, np.ndarray], dict[str, list]]]] = {}
    timelines: set[str] = set()
    static: set[str] = set()
    rows: dict[str, int] = {}
    for chunk in store.stream():
        entity = chunk.entity_path
        batch = chunk.to_record_batch()
        names = set(chunk.timeline_names)
        timelines |= names
        times = {}
        for name in names:
            col = batch.column(name)
            if str(col.type).startswith("duration"):
                times[name] = np.asarray(col.cast("int64").to_numpy(zero_copy_only=False))
            else:
                times[name] = np.asarray(col.to_numpy(zero_copy_only=False), dtype=np.int64)
        comps = {f.name: batch.column(f.name) for f in batch.schema
                 if f.name not in names and not f.name.startswith("rerun.controls")}
        data.setdefault(entity, []).append((times, comps))
        rows[entity] = rows.get(entity, 0) + chunk.num_rows
        if chunk.is_static:
            static.add(entity)
    cli_ok = None
    if run_cli:
        result = subprocess.run([rerun_executable(), "rrd", "verify", "--check-footers",
                                 "true" if has_footer else "false", str(path)],
                                capture_output=True, text=True, timeout=120,
                                env={**os.environ, "RERUN_ANALYTICS": "0"})
        cli_ok = result.returncode == 0
        if not cli_ok:
            log.warning("rerun rrd verify %s: %s", path, result.stderr.strip()[-1000:])

    def _key(entity: str) -> str:
        return entity if entity.startswith("/") else f"/{entity}"

    def component(entity: str, component_name: str, timeline: str = TICK):
        t_parts, v_parts = [], []
        for times, comps in data.get(_key(entity), []):
            if timeline not in times or component_name not in comps:
                continue
            t_parts.append(times[timeline])
            v_parts.extend(comps[component_name].to_pylist())
        if not t_parts:
            return np.zeros(0, dtype=np.int64), []
        t = np.concatenate(t_parts)
        order = np.argsort(t, kind="stable")
        return t[order], [v_parts[i] for i in order]

    def series(entity: str, timeline: str = TICK):
        t, values = component(entity, "Scalars:scalars", timeline)
        v = np.array([x[0] if x else np.nan for x in values], dtype=float)
        return t, v

    def scalar_at(entity: str, timeline: str, at: float) -> float:
        t, v = series(entity, timeline)
        if len(t) == 0:
            return math.nan
        return float(np.interp(at, t.astype(float), v))

    return {
        "path": str(path),
        "recordings": [(r.application_id, r.recording_id) for r in recordings],
        "blueprints": len(blueprints),
        "has_footer": has_footer,
        "cli_verified": cli_ok,
        "timelines": sorted(timelines),
        "entities": sorted(data),
        "static_entities": sorted(static),
        "rows": rows,
        "series": series,
        "component": component,
        "scalar_at": scalar_at,
    }


__all__ = [
    "RECORDING_APP_ID", "SIM_TIME", "TICK", "S_MM", "SIGNALS", "DERIVED", "RoadGeometry",
    "open_recording", "spawn_viewer", "part_path", "disable_analytics", "rerun_executable",
    "log_columns", "derive_columns", "log_scene_static", "log_scene_columns", "log_plan",
    "log_plan_record", "log_planning", "log_run", "activation_time_s", "default_blueprint",
    "send_default_blueprint", "scene_bounds", "flush_recording", "close_recording", "close_all",
    "merge_rrd_parts", "verify_rrd",
]
