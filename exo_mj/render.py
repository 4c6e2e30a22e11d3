"""Offscreen frames and MP4 video of the knee, from MuJoCo's own renderer.

:class:`FrameRenderer` draws the model at given joint angles through the named camera of the
MJCF (``side``): an OpenGL context of the first backend that works, an ``MjrContext`` with
an offscreen buffer, ``mjv_updateScene`` → ``mjr_render`` → ``mjr_readPixels``, and
optionally a text overlay (t and F_hm) drawn by ``mjr_overlay``.  Poses are set on a scratch
``MjData`` (``mj_kinematics`` and ``mj_camlight`` only), so rendering never touches a
simulation's data.

Backends.  ``MUJOCO_GL`` chooses one (egl, osmesa, glfw); unset, we try
:data:`BACKENDS` in order: EGL (headless, Mesa llvmpipe on a machine without a GPU), OSMesa,
then GLFW (needs a display).  :class:`NoGLBackend` names what was tried and what to install.

:func:`render_run` turns a finished run's ``timeseries.csv`` into an MP4 (imageio with the
ffmpeg plugin of imageio-ffmpeg; extra ``.[video]``): frame i shows the sample nearest to
t_i = i/fps, for every t_i in the run, so a run of T seconds gives round(T·fps) frames.
"""

from __future__ import annotations

import contextlib
import csv
import importlib
import math
import os
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

import mujoco
import numpy as np

from .model import KneeExoModel, ModelError

#: Backends tried in order when MUJOCO_GL is unset.
BACKENDS = ("egl", "osmesa", "glfw")
DEFAULT_CAMERA = "side"
FALLBACK_LOOKAT_M = (0.1, 0.0, 0.45)  #: free camera of a model without "side": the side camera's view
FALLBACK_DISTANCE_M = 1.3
SHADOW_MAP_PX = 1024  #: side of the shadow map [px] (visual quality; see FrameRenderer)
#: What to install per backend (Debian/Ubuntu package names).
INSTALL_HINT = (
    "install EGL (apt-get install libegl1 libgl1-mesa-dri) or OSMesa (apt-get install libosmesa6) "
    "and set MUJOCO_GL=egl or MUJOCO_GL=osmesa"
)
#: Columns of timeseries.csv a video needs.
VIDEO_COLUMNS = ("t_s", "q_rad", "qh_rad", "f_hm")


class NoGLBackend(RuntimeError):
    """No OpenGL backend could open an offscreen context."""


class RenderError(ValueError):
    """Bad input to rendering: a missing or unreadable trajectory, bad size or fps."""


def _context_class(backend: str):
    module = {"egl": "mujoco.egl", "osmesa": "mujoco.osmesa", "glfw": "mujoco.glfw"}.get(backend)
    if module is None:
        raise ValueError(f"unknown MUJOCO_GL backend {backend!r}; valid: {', '.join(BACKENDS)}")
    return importlib.import_module(module).GLContext


def _brief(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text if len(text) <= 90 else text[:90].rsplit(' ', 1)[0] + ' ...'}"


def open_gl_context(model: mujoco.MjModel, width: int, height: int, font: int):
    """(GL context, MjrContext, backend name) of the first backend on which MuJoCo can make
    its rendering context; raises :class:`NoGLBackend`.  (A GLFW context without a display is
    created without an error; only MuJoCo's context creation shows that it does not work.)"""
    requested = os.environ.get("MUJOCO_GL", "").strip().lower()
    candidates = (requested,) if requested in BACKENDS else BACKENDS
    tried = []
    # A backend whose library is missing leaves a half-built GLContext whose __del__ fails
    # noisily when the exception is dropped; that is the failure already reported here.
    hook = sys.unraisablehook
    sys.unraisablehook = lambda unraisable: None
    try:
        for backend in candidates:
            gl = None
            try:
                with warnings.catch_warnings():  # GLFW warns for each call it cannot make
                    warnings.simplefilter("ignore")
                    gl = _context_class(backend)(width, height)
                    gl.make_current()
                    return gl, mujoco.MjrContext(model, font), backend
            except Exception as exc:  # each backend fails in its own way (ImportError, EGL/GLFW errors)
                tried.append(f"{backend} ({_brief(exc)})")
                with contextlib.suppress(Exception):
                    if gl is not None:
                        gl.free()
    finally:
        sys.unraisablehook = hook
    raise NoGLBackend(
        f"no OpenGL backend for offscreen rendering; tried MUJOCO_GL = {', '.join(tried)}; {INSTALL_HINT}"
    )


class FrameRenderer:
    """RGB frames of ``km``'s model through camera ``camera`` (uint8, height × width × 3).

    Args:
        km: the validated model (its knee and human-limb qpos indices place the poses).
        width, height: frame size [px], 16..4096.
        camera: name of a camera of the MJCF; a model without the default ``side`` camera
            is seen from the same place by a free camera.
    """

    def __init__(self, km: KneeExoModel, width: int = 640, height: int = 480, camera: str = DEFAULT_CAMERA) -> None:
        for name, v in (("width", width), ("height", height)):
            if not (isinstance(v, (int, np.integer)) and 16 <= v <= 4096):
                raise RenderError(f"{name} = {v!r} px must be a whole number in [16, 4096]")
        m = km.model
        cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cam < 0 and camera != DEFAULT_CAMERA:
            names = [m.camera(i).name for i in range(m.ncam)]
            raise ModelError(f"model has no camera named {camera!r}; cameras present: {names}")
        self.km, self.model = km, m
        self.width, self.height = int(width), int(height)
        # Visual settings only (no effect on the physics): the offscreen buffer must hold the
        # frame, and a 1024² shadow map is ample at these sizes, while MuJoCo's default 4096²
        # makes a frame ~10x slower on a software renderer (Mesa llvmpipe).
        m.vis.global_.offwidth = max(int(m.vis.global_.offwidth), self.width)
        m.vis.global_.offheight = max(int(m.vis.global_.offheight), self.height)
        m.vis.quality.shadowsize = min(int(m.vis.quality.shadowsize), SHADOW_MAP_PX)
        font = mujoco.mjtFontScale.mjFONTSCALE_150 if self.width >= 480 else mujoco.mjtFontScale.mjFONTSCALE_100
        self._gl, self._ctx, self.backend = open_gl_context(m, self.width, self.height, font)
        self._data = mujoco.MjData(m)
        self._scene = mujoco.MjvScene(m, maxgeom=1000)
        self._camera = mujoco.MjvCamera()
        if cam >= 0:
            self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
            self._camera.fixedcamid = cam
        else:  # a model without the side camera (an older MJCF): the same view, as a free camera
            self._camera.type = mujoco.mjtCamera.mjCAMERA_FREE
            self._camera.lookat[:] = FALLBACK_LOOKAT_M
            self._camera.distance = FALLBACK_DISTANCE_M
            self._camera.azimuth, self._camera.elevation = 90.0, 0.0  # looking along +y, level
        self._option = mujoco.MjvOption()
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self._rect = mujoco.MjrRect(0, 0, self.width, self.height)
        self._pixels = np.zeros((self.height, self.width, 3), dtype=np.uint8)

    def render_qpos(self, qpos: np.ndarray, overlay: str | None = None) -> np.ndarray:
        """The frame of the model at joint positions ``qpos`` (a copy)."""
        d = self._data
        d.qpos[:] = qpos
        return self._render(overlay)

    def render_angles(self, q_rad: float, qh_rad: float, overlay: str | None = None) -> np.ndarray:
        """The frame with the knee at ``q_rad`` and the human limb at ``qh_rad`` [rad]."""
        d = self._data
        d.qpos[self.km.knee_qpos] = q_rad
        d.qpos[self.km.human_qpos] = qh_rad
        return self._render(overlay)

    def _render(self, overlay: str | None) -> np.ndarray:
        m, d = self.model, self._data
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        self._gl.make_current()
        mujoco.mjv_updateScene(m, d, self._option, None, self._camera, mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        mujoco.mjr_render(self._rect, self._scene, self._ctx)
        if overlay:
            left, _, right = overlay.partition("\t")
            mujoco.mjr_overlay(
                mujoco.mjtFont.mjFONT_NORMAL, mujoco.mjtGridPos.mjGRID_TOPLEFT, self._rect, left, right, self._ctx
            )
        mujoco.mjr_readPixels(self._pixels, None, self._rect, self._ctx)
        return np.flipud(self._pixels).copy()  # OpenGL's rows run bottom-up

    def close(self) -> None:
        ctx, self._ctx = getattr(self, "_ctx", None), None
        gl, self._gl = getattr(self, "_gl", None), None
        if ctx is not None:
            ctx.free()
        if gl is not None:
            gl.free()

    def __enter__(self) -> FrameRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def overlay_text(t_s: float, f_hm_nm: float) -> str:
    """The overlay: labels and values, separated by a tab (mjr_overlay's two columns)."""
    return f"t\nF_hm\t{t_s:6.2f} s\n{f_hm_nm:+7.2f} N*m"


# -- from a run's trajectory to an MP4 -------------------------------------------------------------
def read_trajectory(path: str | Path) -> dict[str, np.ndarray]:
    """The :data:`VIDEO_COLUMNS` of a run's ``timeseries.csv``; RenderError if missing or unreadable."""
    p = Path(path)
    if p.is_dir():
        p = p / "timeseries.csv"
    if not p.is_file():
        raise RenderError(f"no trajectory {p} (render takes the directory of a finished exo-mj run)")
    try:
        with p.open(newline="") as fh:
            rows = csv.reader(fh)
            header = next(rows, [])
            missing = [c for c in VIDEO_COLUMNS if c not in header]
            if missing:
                raise RenderError(f"trajectory {p} lacks the column(s) {missing} (header {header[:6]}...)")
            idx = [header.index(c) for c in VIDEO_COLUMNS]
            values = [[float(row[i]) for i in idx] for row in rows if row]
    except (OSError, UnicodeDecodeError, ValueError, IndexError) as exc:
        if isinstance(exc, RenderError):
            raise
        raise RenderError(f"trajectory {p} is unreadable: {type(exc).__name__}: {exc}") from None
    if not values:
        raise RenderError(f"trajectory {p} has no samples")
    arr = np.array(values)
    if not np.all(np.isfinite(arr[:, :2])) or np.any(np.diff(arr[:, 0]) <= 0):
        raise RenderError(f"trajectory {p}: t_s must increase and t_s, q_rad be finite")
    return {c: arr[:, i] for i, c in enumerate(VIDEO_COLUMNS)}


def frame_samples(t_s: np.ndarray, fps: float) -> np.ndarray:
    """Index of the sample shown in each frame: the one nearest t_i = t_0 + i/fps, for every
    t_i before the run's end t_last + ts (ts = the sample spacing)."""
    ts = float(t_s[1] - t_s[0]) if t_s.size > 1 else 1.0 / fps
    end = float(t_s[-1]) + ts
    n = max(1, int(math.floor((end - float(t_s[0])) * fps + 1e-6)))
    t_frames = float(t_s[0]) + np.arange(n) / fps
    return np.clip(np.rint((t_frames - t_s[0]) / ts).astype(int), 0, t_s.size - 1)


def _writer(out: Path, fps: float):
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401  (the ffmpeg binary imageio writes MP4 with)
    except ImportError:
        raise RenderError("writing MP4 needs imageio and imageio-ffmpeg: pip install 'exo-mj[video]'") from None
    return imageio.get_writer(str(out), fps=fps, codec="libx264", macro_block_size=1, quality=7)


def write_video(
    km: KneeExoModel,
    traj: dict[str, np.ndarray],
    out: str | Path,
    *,
    fps: float = 30.0,
    width: int = 640,
    height: int = 480,
    overlay: bool = True,
    camera: str = DEFAULT_CAMERA,
) -> int:
    """Render ``traj`` (columns :data:`VIDEO_COLUMNS`) into the MP4 ``out``; returns the frame count."""
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and 1.0 <= fps <= 240.0):
        raise RenderError(f"fps = {fps!r} must be a number in [1, 240]")
    out = Path(out)
    if out.suffix.lower() != ".mp4":
        raise RenderError(f"video file {out} must end in .mp4")
    if width % 2 or height % 2:
        raise RenderError(f"frame size {width}x{height} px must be even in both directions (H.264)")
    if not out.parent.is_dir():
        raise RenderError(f"cannot write {out}: directory {out.parent} does not exist")
    idx = frame_samples(traj["t_s"], fps)
    with FrameRenderer(km, width, height, camera) as fr:
        writer = _writer(out, fps)
        try:
            for i in idx:
                text = overlay_text(traj["t_s"][i], traj["f_hm"][i]) if overlay else None
                writer.append_data(fr.render_angles(traj["q_rad"][i], traj["qh_rad"][i], text))
        finally:
            writer.close()
    return int(idx.size)


def render_run(
    run_dir: str | Path,
    out: str | Path | None = None,
    *,
    model_path: str | Path | None = None,
    fps: float = 30.0,
    width: int = 640,
    height: int = 480,
    overlay: bool = True,
    recording: bool = True,
) -> tuple[Path, int]:
    """The video of a finished run: ``run_dir/timeseries.csv`` → ``out`` (default run_dir/run.mp4).

    The model is the run's own (``result.json``: path and edits, e.g. the payload), unless
    ``model_path`` is given; the edits only change masses, which the video does not show.
    ``recording``: also write the video as a Rerun recording beside the MP4 (run.mp4 →
    run.video.rrd, :func:`exo_mj.record.log_video`) with the run recording's id from
    result.json, so that ``rerun run.rrd run.video.rrd`` shows it beside the plots.
    """
    from .model import load_model

    run_dir = Path(run_dir)
    traj = read_trajectory(run_dir)
    km = load_model(model_path if model_path is not None else _run_model_path(run_dir))
    target = Path(out) if out is not None else run_dir / "run.mp4"
    frames = write_video(km, traj, target, fps=fps, width=width, height=height, overlay=overlay)
    if recording:
        from .record import log_video

        log_video(
            target, video_recording_path(target), recording_id=_run_field(run_dir, "outputs", "rerun", "recording_id")
        )
    return target, frames


def video_recording_path(mp4: str | Path) -> Path:
    """Where :func:`render_run` writes the Rerun recording of the video ``mp4``."""
    mp4 = Path(mp4)
    return mp4.parent / f"{mp4.stem}.video.rrd"


def _run_field(run_dir: Path, *keys: str):
    """A field of the run's result.json, or None."""
    import json

    try:
        value = json.loads((run_dir / "result.json").read_text())
        for key in keys:
            value = value[key]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return value


def _run_model_path(run_dir: Path) -> Path | None:
    path = _run_field(run_dir, "model", "path")
    return Path(path) if isinstance(path, str) and Path(path).is_file() else None


def read_video(path: str | Path) -> Sequence[np.ndarray]:
    """All frames of an MP4 (for tests and checks)."""
    import imageio.v2 as imageio

    return list(imageio.mimread(str(path), memtest=False))
