"""Writers for a finished run: timeseries.csv, result.json and a Rerun recording.

The recorder itself is :class:`exo_mj.trajectory.TrajectoryBuffer` (numpy rows
filled in the loop). Everything here runs once, after the loop, on a
:class:`~exo_mj.trajectory.Trajectory`: Rerun gets whole columns through
``send_columns`` (one ``rr.log`` call costs more than a physics step, so logging every
step would cost more than the physics), with a blueprint built in code.

Rerun layout (entity paths follow the signal tree, see :data:`ENTITY`)::

    joint/{q, q_h, x2d, qdot, qdot_ref}      interaction/{f_hm, f_hm_measured}
    hydraulics/{p1, p2, tau_cyl}             valve/{u, u_raw, u_ctrl, xv}
    adaptation/theta_hat_{1, 2, e}           errors/{z1, z2}
    force_loop/{x1, alpha1, x2d, x2d_dot}    sensors/{q, qdot, p1, p2}
    other/<column>                           any column not in ENTITY
    world/<body>/<geom>                      3D scene; world/<body> carries the pose
    world/cylinder                           line strip through the cylinder sites

Time is the ``"time"`` timeline, a duration: ``t_s`` rounded to integer
nanoseconds (Rerun stores durations as int64 ns).

``rerun`` is imported inside the functions that use it: importing it takes longer than
importing mujoco, and writing CSV/JSON needs none of it.
"""

from __future__ import annotations

import json
import os
import uuid
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from .files import atomic_write_text, to_json_types
from .trajectory import CORE_COLUMNS, Trajectory

# --------------------------------------------------------------------------- CSV / JSON


def _ordered_columns(names: Sequence[str]) -> list[str]:
    core = [c for c in CORE_COLUMNS if c in names]  # CORE_COLUMNS starts with t_s
    return core + sorted(set(names) - set(core))


def write_timeseries_csv(traj: Trajectory, path: str | Path) -> None:
    """Write all columns to CSV: t_s, then CORE_COLUMNS order, then the rest sorted.

    '%.17g' is the shortest fixed format that round-trips every float64 exactly.
    """
    names = _ordered_columns(list(traj.columns))
    data = np.column_stack([np.asarray(traj.columns[c], dtype=np.float64) for c in names])
    np.savetxt(path, data, fmt="%.17g", delimiter=",", header=",".join(names), comments="")


def read_timeseries_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Inverse of :func:`write_timeseries_csv` (bitwise exact)."""
    with open(path, encoding="utf-8") as f:
        names = f.readline().strip().split(",")
        with warnings.catch_warnings():  # a zero-row run is valid; loadtxt warns on it
            warnings.simplefilter("ignore", UserWarning)
            data = np.loadtxt(f, delimiter=",", dtype=np.float64, ndmin=2)
    data = data.reshape(-1, len(names))
    return {c: data[:, i].copy() for i, c in enumerate(names)}


def write_result_json(path: str | Path, payload: Mapping[str, Any]) -> None:
    """Write ``payload`` as sorted, indented JSON, atomically (a reader never sees a
    half-written result, even if the run is killed mid-write); NaN and ±inf become null."""
    text = json.dumps(to_json_types(payload), sort_keys=True, indent=2, allow_nan=False) + "\n"
    atomic_write_text(path, text)


# --------------------------------------------------------------------------- Rerun tables


class _Series(NamedTuple):
    entity: str
    label: str
    rgb: tuple[int, int, int]


# Measured signals reuse the hue of their true signal, lighter, so overlays pair up.
_SERIES: dict[str, _Series] = {
    "q_rad": _Series("joint/q", "q [rad]", (31, 119, 180)),
    "qh_rad": _Series("joint/q_h", "q_h human [rad]", (255, 127, 14)),
    "q_ref_rad": _Series("joint/x2d", "x2d reference [rad]", (44, 160, 44)),
    "qdot_rad_s": _Series("joint/qdot", "q̇ [rad/s]", (31, 119, 180)),
    "qdot_ref_rad_s": _Series("joint/qdot_ref", "ẋ2d [rad/s]", (44, 160, 44)),
    "f_hm": _Series("interaction/f_hm", "F_hm [N·m]", (214, 39, 40)),
    "meas_f_hm_nm": _Series("interaction/f_hm_measured", "F_hm measured [N·m]", (255, 152, 150)),
    "p1_pa": _Series("hydraulics/p1", "P1 [Pa]", (148, 103, 189)),
    "p2_pa": _Series("hydraulics/p2", "P2 [Pa]", (140, 86, 75)),
    "tau_cyl_nm": _Series("hydraulics/tau_cyl", "cylinder torque [N·m]", (227, 119, 194)),
    "u": _Series("valve/u", "u saturated", (31, 119, 180)),
    "ctrl_u_raw": _Series("valve/u_raw", "u raw", (174, 199, 232)),
    "ctrl_u": _Series("valve/u_ctrl", "u controller", (23, 190, 207)),
    "xv": _Series("valve/xv", "spool x_v", (255, 127, 14)),
    "ctrl_theta_hat_1": _Series("adaptation/theta_hat_1", "θ̂1", (31, 119, 180)),
    "ctrl_theta_hat_2": _Series("adaptation/theta_hat_2", "θ̂2", (255, 127, 14)),
    "ctrl_theta_hat_e": _Series("adaptation/theta_hat_e", "θ̂e", (44, 160, 44)),
    "ctrl_z1": _Series("errors/z1", "z1 force error", (214, 39, 40)),
    "ctrl_z2": _Series("errors/z2", "z2 motion error", (148, 103, 189)),
    "ctrl_x1": _Series("force_loop/x1", "x1", (214, 39, 40)),
    "ctrl_alpha1": _Series("force_loop/alpha1", "α1", (44, 160, 44)),
    "ctrl_x2d": _Series("force_loop/x2d", "x2d", (31, 119, 180)),
    "ctrl_x2d_dot": _Series("force_loop/x2d_dot", "ẋ2d", (255, 127, 14)),
    "meas_q_rad": _Series("sensors/q", "q encoder [rad]", (174, 199, 232)),
    "meas_qdot_rad_s": _Series("sensors/qdot", "q̇ estimate [rad/s]", (174, 199, 232)),
    "meas_p1_pa": _Series("sensors/p1", "P1 sensor [Pa]", (197, 176, 213)),
    "meas_p2_pa": _Series("sensors/p2", "P2 sensor [Pa]", (196, 156, 148)),
}

#: Trajectory column → Rerun entity path. Columns not listed go to ``other/<column>``.
ENTITY: dict[str, str] = {c: s.entity for c, s in _SERIES.items()}

TIMELINE = "time"

# (view name, entity queries); the first group is the main grid, the second the side tabs.
_MAIN_VIEWS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("Joint", ("joint/q", "joint/q_h", "joint/x2d")),
    ("Interaction force", ("interaction/**",)),
    ("Pressures", ("hydraulics/p1", "hydraulics/p2")),
    ("Valve", ("valve/**",)),
    ("Estimates", ("adaptation/**",)),
    ("Errors", ("errors/**",)),
)
_SIDE_VIEWS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("Velocity", ("joint/qdot", "joint/qdot_ref", "sensors/qdot")),
    ("Force loop", ("force_loop/**",)),
    ("Cylinder torque", ("hydraulics/tau_cyl",)),
    ("Sensors", ("sensors/**",)),
    ("Other", ("other/**",)),
)


def _series(column: str) -> _Series:
    return _SERIES.get(column, _Series(f"other/{column}", column, (127, 127, 127)))


def blueprint():
    """Default layout: 3D mechanism + side tabs on the left, main plots in a 2-column grid."""
    import rerun.blueprint as rrb

    def plots(views):
        return [rrb.TimeSeriesView(name=n, origin="/", contents=list(q)) for n, q in views]

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(name="Mechanism", origin="world"),
                rrb.Tabs(*plots(_SIDE_VIEWS)),
                row_shares=[3, 2],
            ),
            rrb.Grid(*plots(_MAIN_VIEWS), grid_columns=2),
            column_shares=[2, 3],
        ),
        collapse_panels=False,
    )


# --------------------------------------------------------------------------- 3D scene


@dataclass(frozen=True)
class Geom:
    """One visual geom in its body frame (MuJoCo conventions).

    ``size`` is MuJoCo's: box half-sizes; sphere (r,); capsule/cylinder (r, half-length
    along local z); ellipsoid radii. ``quat`` is (w, x, y, z).
    """

    body: str
    name: str
    type: str  # "box" | "sphere" | "capsule" | "cylinder" | "ellipsoid"
    size: tuple[float, ...]
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]
    rgba: tuple[float, float, float, float]


@dataclass(frozen=True)
class Scene:
    body_names: tuple[str, ...]
    geoms: tuple[Geom, ...]


_PRIMITIVES = ("box", "sphere", "capsule", "cylinder", "ellipsoid")


def scene_from_model(m, body_names: Sequence[str]) -> Scene:
    """Primitive geoms of ``body_names`` from a compiled ``mujoco.MjModel``.

    Skips geoms MuJoCo hides by default (group ≥ 3, where collision geoms live by
    Menagerie convention), fully transparent ones, and non-primitives (plane, mesh,
    hfield), which have no Rerun shape without extra assets.
    """
    import mujoco

    kind = {int(getattr(mujoco.mjtGeom, f"mjGEOM_{t.upper()}")): t for t in _PRIMITIVES}
    nsize = {"box": 3, "sphere": 1, "capsule": 2, "cylinder": 2, "ellipsoid": 3}
    geoms = []
    for body in body_names:
        try:
            bid = m.body(body).id
        except KeyError:
            names = [m.body(i).name for i in range(m.nbody)]
            raise KeyError(f"no body {body!r} in model; bodies are {names}") from None
        for g in np.flatnonzero(m.geom_bodyid == bid):
            t = kind.get(int(m.geom_type[g]))
            matid = int(m.geom_matid[g])
            rgba = m.mat_rgba[matid] if matid >= 0 else m.geom_rgba[g]
            if t is None or m.geom_group[g] >= 3 or rgba[3] == 0:
                continue
            geoms.append(
                Geom(
                    body=body,
                    name=m.geom(int(g)).name or f"geom_{g}",
                    type=t,
                    size=tuple(float(x) for x in m.geom_size[g][: nsize[t]]),
                    pos=tuple(float(x) for x in m.geom_pos[g]),
                    quat=tuple(float(x) for x in m.geom_quat[g]),
                    rgba=tuple(float(x) for x in rgba),
                )
            )
    return Scene(body_names=tuple(body_names), geoms=tuple(geoms))


def _xyzw(wxyz: np.ndarray) -> np.ndarray:
    return np.asarray(wxyz, dtype=np.float64)[..., [1, 2, 3, 0]]


def _geom_archetype(g: Geom):
    """Rerun shape for one geom, placed by the archetype's own pose fields."""
    import rerun as rr

    common = dict(quaternions=[_xyzw(g.quat)], colors=[[round(255 * c) for c in g.rgba]], fill_mode="solid")
    if g.type == "box":
        return rr.Boxes3D(half_sizes=[g.size], centers=[g.pos], **common)
    if g.type in ("sphere", "ellipsoid"):
        half = g.size * 3 if g.type == "sphere" else g.size
        return rr.Ellipsoids3D(half_sizes=[half], centers=[g.pos], **common)
    r, half_len = g.size
    if g.type == "cylinder":  # Rerun cylinders are centred on their origin, like MuJoCo's
        return rr.Cylinders3D(lengths=[2 * half_len], radii=[r], centers=[g.pos], **common)
    # Rerun capsules run from their origin to +length along local z; MuJoCo's are centred.
    import mujoco

    offset = np.zeros(3)
    mujoco.mju_rotVecQuat(offset, np.array([0.0, 0.0, half_len]), np.asarray(g.quat))
    return rr.Capsules3D(lengths=[2 * half_len], radii=[r], translations=[np.asarray(g.pos) - offset], **common)


# --------------------------------------------------------------------------- Rerun writer

_CYLINDER_RADIUS_M = 0.012  # display only: the model has the cylinder's end sites, no cylinder geom


def _time_index(t_s: np.ndarray):
    """Duration index in exact ns: rr.TimeColumn truncates float seconds (0.29 s → 289999999 ns)."""
    import rerun as rr

    ns = np.round(np.asarray(t_s, dtype=np.float64) * 1e9).astype(np.int64)
    return rr.TimeColumn(TIMELINE, duration=ns.astype("timedelta64[ns]"))


def _send_scalars(rec, traj: Trajectory, index) -> None:
    import rerun as rr

    for column in _ordered_columns([c for c in traj.columns if c != "t_s"]):  # t_s is the index
        values = np.asarray(traj.columns[column], dtype=np.float64)
        if np.isnan(values).all():  # also skips zero-row runs
            continue
        s = _series(column)
        rec.log(s.entity, rr.SeriesLines(names=s.label, colors=[s.rgb]), static=True, strict=True)
        rec.send_columns(s.entity, indexes=[index], columns=rr.Scalars.columns(scalars=values), strict=True)


def _world(*parts: str) -> str:
    """Entity path under world/; MuJoCo names may contain '/' or spaces, so escape them."""
    import rerun as rr

    return "/".join(["world", *(rr.escape_entity_path_part(p) for p in parts)])


def _send_scene(rec, traj: Trajectory, scene: Scene | None, index) -> None:
    import rerun as rr

    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True, strict=True)  # MuJoCo is z-up
    if scene is not None:
        for g in scene.geoms:
            rec.log(_world(g.body, g.name), _geom_archetype(g), static=True, strict=True)
    if traj.n == 0:
        return
    # Body poses are world poses, so each body is a direct child of "world".
    for i, body in enumerate(traj.body_names):
        rec.send_columns(
            _world(body),
            indexes=[index],
            columns=rr.Transform3D.columns(translation=traj.body_pos_m[:, i], quaternion=_xyzw(traj.body_quat[:, i])),
            strict=True,
        )
    if len(traj.site_names) >= 2:
        rec.log(
            "world/cylinder",
            rr.LineStrips3D.from_fields(radii=[_CYLINDER_RADIUS_M], colors=[(90, 90, 90)], labels=["cylinder"]),
            static=True,
            strict=True,
        )
        # One strip (through all recorded sites, in order) per tick.
        strips = rr.LineStrips3D.columns(strips=traj.site_pos_m)
        rec.send_columns("world/cylinder", indexes=[index], columns=strips, strict=True)


def log_trajectory(
    traj: Trajectory,
    *,
    rrd_path: str | Path | None = None,
    spawn: bool = False,
    connect_url: str | None = None,
    app_id: str = "exo_mj",
    recording_name: str | None = None,
    scene: Scene | None = None,
    flush_timeout_s: float | None = None,
    recording_id: str | None = None,
) -> None:
    """Send a finished run to Rerun: a .rrd file, a spawned viewer, or a running viewer.

    ``recording_id``: the recording's id (default a fresh UUID); a second file written with the
    same id and ``app_id`` (the run's video, :func:`log_video`) merges with it in the viewer.

    ``flush_timeout_s``: the longest wait for a viewer to take the data
    (``RecordingStream.flush(timeout_sec=…)``; None: until it is delivered, right for a file);
    Rerun raises RuntimeError when it cannot deliver in that time.

    Exactly one of ``rrd_path``, ``spawn`` and ``connect_url`` (e.g.
    ``"rerun+http://127.0.0.1:9876/proxy"``) must be given. Each call uses its own
    ``RecordingStream`` with a fresh recording id, so repeated calls in one process
    never mix and the global recording is left untouched.

    For a live viewer Rerun's own log lines are silenced (unless RUST_LOG is set): a viewer that
    cannot be reached raises here, and the caller reports it once.
    """
    if spawn or connect_url is not None:
        os.environ.setdefault("RUST_LOG", "off")
    import rerun as rr

    modes = (rrd_path is not None) + bool(spawn) + (connect_url is not None)
    if modes != 1:
        raise ValueError(
            f"give exactly one of rrd_path, spawn, connect_url (got rrd_path={rrd_path!r}, "
            f"spawn={spawn!r}, connect_url={connect_url!r})"
        )
    # Check before opening the sink, so a bad call leaves no half-written file behind.
    if not np.isfinite(traj.t_s).all():
        raise ValueError("t_s has non-finite values; the Rerun time index needs finite times")
    if scene is not None and (missing := set(scene.body_names) - set(traj.body_names)):
        raise ValueError(f"scene bodies {sorted(missing)} have no recorded pose; trajectory has {traj.body_names}")
    bp = blueprint()
    rec = rr.RecordingStream(app_id, recording_id=recording_id or uuid.uuid4())
    if rrd_path is not None:
        rec.save(rrd_path, default_blueprint=bp)
    elif spawn:
        rec.spawn(default_blueprint=bp)
    else:
        rec.connect_grpc(connect_url, default_blueprint=bp)
    try:
        if recording_name is not None:
            rec.send_recording_name(recording_name)
        index = _time_index(traj.t_s)
        _send_scalars(rec, traj, index)
        _send_scene(rec, traj, scene, index)
        if flush_timeout_s is None:
            rec.flush()
        else:
            rec.flush(timeout_sec=flush_timeout_s)
    finally:
        if rrd_path is not None:  # closes the file and writes its footer
            rec.disconnect()


#: Entity of a run's video in its Rerun recording.
VIDEO_ENTITY = "video"


def log_video(
    mp4_path: str | Path,
    rrd_path: str | Path,
    *,
    recording_id: str | None = None,
    app_id: str = "exo_mj",
    recording_name: str | None = None,
) -> int:
    """Write the MP4 of a run into the .rrd ``rrd_path`` as Rerun video: the file as an
    ``AssetVideo`` (static) at :data:`VIDEO_ENTITY`, and a ``VideoFrameReference`` per frame on
    the run's ``"time"`` timeline at the frame's own timestamp (the video plays in run time,
    frame k at t = k/fps).  With the run recording's ``recording_id`` the viewer merges the two
    files (``rerun run.rrd run.video.rrd``) and shows the video beside the plots.  Returns the
    number of frames.  H.264 MP4s need a viewer that can decode them (the native viewer uses
    the ffmpeg on the PATH)."""
    import rerun as rr

    video = rr.AssetVideo(path=str(mp4_path))
    ts_ns = np.asarray(video.read_frame_timestamps_nanos(), dtype=np.int64)
    rec = rr.RecordingStream(app_id, recording_id=recording_id or uuid.uuid4())
    rec.save(str(rrd_path))
    try:
        if recording_name is not None:
            rec.send_recording_name(recording_name)
        rec.log(VIDEO_ENTITY, video, static=True)
        rec.send_columns(
            VIDEO_ENTITY,
            indexes=[rr.TimeColumn(TIMELINE, duration=ts_ns.astype("timedelta64[ns]"))],
            columns=rr.VideoFrameReference.columns_nanos(ts_ns),
        )
        rec.flush()
    finally:
        rec.disconnect()
    return int(ts_ns.size)


# --------------------------------------------------------------------------- reading back


def read_rrd_scalars(path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Entity path → (times [s], values) of every Scalars series in a .rrd, sorted by time.

    Needs no viewer: reads chunks with ``rerun.chunk.RrdReader``.
    """
    import pyarrow as pa
    import pyarrow.compute as pc
    from rerun.chunk import RrdReader

    parts: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for chunk in RrdReader(path).stream():
        if chunk.is_static or TIMELINE not in chunk.timeline_names:
            continue
        rb = chunk.to_record_batch()
        if "Scalars:scalars" not in rb.schema.names:
            continue
        lists = rb.column("Scalars:scalars")
        if pc.any(pc.not_equal(pc.list_value_length(lists), 1)).as_py():
            raise ValueError(f"{chunk.entity_path}: expected one scalar per row")
        ns = rb.column(TIMELINE).cast(pa.int64()).to_numpy()
        values = pc.list_flatten(lists).to_numpy(zero_copy_only=False)
        parts.setdefault(chunk.entity_path.lstrip("/"), []).append((ns, values))
    out = {}
    for entity, chunks in parts.items():
        ns = np.concatenate([c[0] for c in chunks])
        values = np.concatenate([c[1] for c in chunks])
        order = np.argsort(ns, kind="stable")
        out[entity] = (ns[order] / 1e9, values[order])
    return out
