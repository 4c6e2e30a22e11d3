"""Offscreen video of a run (exo_mj.render, ``exo-mj render``, ``run --video``) and the
viewer's headless refusal (``exo-mj view``).

Rendering tests run with MUJOCO_GL=egl (set here unless the caller chose a backend) and are
skipped, with the reason, where no backend can make a context; the MP4 tests also need the
'video' extra (imageio, imageio-ffmpeg).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from exo_mj.cli import main as cli_main  # noqa: E402
from exo_mj.model import load_model  # noqa: E402
from exo_mj.render import FrameRenderer, NoGLBackend, read_trajectory  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def km():
    return load_model()


@pytest.fixture(scope="module")
def renderer(km):
    try:
        fr = FrameRenderer(km, 160, 120)
    except NoGLBackend as exc:
        pytest.skip(f"no OpenGL backend for offscreen rendering here: {exc}")
    yield fr
    fr.close()


@pytest.fixture(scope="module")
def video_run(tmp_path_factory, renderer):
    """A 2 s Set3 run with --video at 30 fps, 160x120 px."""
    pytest.importorskip("imageio_ffmpeg", reason="MP4 needs the 'video' extra (imageio, imageio-ffmpeg)")
    out = tmp_path_factory.mktemp("video_run")
    argv = ["run", "--experiment", "set3", "--duration", "2", "--out", str(out), "--no-rrd"]
    assert cli_main([*argv, "--video", str(out / "run.mp4"), "--width", "160", "--height", "120", "--no-overlay"]) == 0
    from exo_mj.render import read_video

    return out, read_video(out / "run.mp4")


def test_two_second_run_gives_60_frames_of_the_asked_size(video_run):
    out, frames = video_run
    assert abs(len(frames) - 60) <= 1
    assert all(f.shape == (120, 160, 3) for f in frames)
    assert (out / "timeseries.csv").is_file() and (out / "result.json").is_file()


def test_frames_change_as_the_knee_moves(video_run):
    """The frame farthest from the first in knee angle differs from it far more than the
    frame nearest to it in angle (the human limb moves too, but with the knee)."""
    out, frames = video_run
    traj = read_trajectory(out)
    from exo_mj.render import frame_samples

    q = traj["q_rad"][frame_samples(traj["t_s"], 30.0)]
    dq = np.abs(q[1:] - q[0])
    assert dq.max() > 0.05, "the knee must move in this run"
    diff = [np.abs(f.astype(int) - frames[0].astype(int)).mean() for f in frames[1:]]
    far, near = int(np.argmax(dq)), int(np.argmin(dq))
    assert diff[far] > 3.0 * diff[near] + 0.5


def test_the_camera_sees_the_shank(km, renderer):
    """Hiding the shank's geoms (robot shank and the human's limb beside it) changes a good
    part of the frame, at the knee angles of the experiments."""
    m = km.model
    shank = [m.geom(n).id for n in ("shank_link", "human_shank")]
    rgba = m.geom_rgba[shank].copy()
    try:
        for q in (0.0, 0.5, 1.2):
            shown = renderer.render_angles(q, q)
            m.geom_rgba[shank, 3] = 0.0
            hidden = renderer.render_angles(q, q)
            m.geom_rgba[shank] = rgba
            changed = np.any(shown != hidden, axis=2).mean()
            assert changed > 0.01, f"q = {q}: only {changed:.2%} of the pixels show the shank"
    finally:
        m.geom_rgba[shank] = rgba


def test_render_command_and_its_bad_input(tmp_path, video_run, capsys):
    out, _ = video_run
    assert cli_main(["render", str(out), "--out", str(tmp_path / "a.mp4"), "--width", "96", "--height", "64"]) == 0
    assert (tmp_path / "a.mp4").stat().st_size > 0
    capsys.readouterr()
    assert cli_main(["render", str(tmp_path)]) == 2  # no trajectory
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "timeseries.csv").write_text("t_s,q_rad,qh_rad,f_hm\n0,0,zero,1\n")
    assert cli_main(["render", str(bad)]) == 2  # unreadable
    assert cli_main(["render", str(out), "--out", str(tmp_path / "b.mp4"), "--width", "97"]) == 2  # odd size
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("exo-mj: error: ") for line in err)
    assert "no trajectory" in err[0] and "unreadable" in err[1] and "even" in err[2]


def test_no_backend_is_one_line_and_exit_2_with_the_run_outputs_intact(tmp_path):
    """MUJOCO_GL=osmesa where OSMesa is missing (or GLFW without a display) stands for a
    machine without a backend; the run's own outputs are still written."""
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env.update(MUJOCO_GL="glfw", PYTHONPATH=str(ROOT))
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "exo_mj.cli", "run", "--experiment", "set3", "--duration", "0.2", "--out", str(out)]
    res = subprocess.run([*cmd, "--no-rrd", "--video", str(out / "v.mp4")], env=env, capture_output=True, text=True)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "MUJOCO_GL = glfw" in lines[0] and "apt-get install" in lines[0]
    assert (out / "timeseries.csv").is_file() and (out / "result.json").is_file() and not (out / "v.mp4").exists()


def test_env_renders_rgb_array(renderer):
    gym = pytest.importorskip("gymnasium", reason="the environments need the 'gym' extra")
    import exo_mj.envs  # noqa: F401

    env = gym.make("exo_mj/KneeExoValve-v0", episode_s=0.2, render_mode="rgb_array", width=96, height=64)
    env.reset(seed=0)
    a = env.render()
    for _ in range(10):
        env.step([-1.0])
    b = env.render()
    env.close()
    assert a.shape == b.shape == (64, 96, 3) and a.dtype == np.uint8 and np.any(a != b)


def test_view_without_a_display_exits_2_quickly():
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env["PYTHONPATH"] = str(ROOT)
    t0 = time.perf_counter()
    res = subprocess.run(
        [sys.executable, "-m", "exo_mj.cli", "view", "--experiment", "set2"],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 2 and time.perf_counter() - t0 < 15
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "needs a display" in lines[0] and "render" in lines[0] and "Rerun" in lines[0]


def test_the_video_goes_into_a_rerun_recording_with_the_runs_id(tmp_path, renderer):
    """run --video with a recording: run.video.rrd holds one VideoFrameReference per frame on
    the run's "time" timeline (60 ± 1 for 2 s at 30 fps), written with the recording id that
    result.json gives for run.rrd, so that the viewer merges the two files."""
    pytest.importorskip("imageio_ffmpeg", reason="MP4 needs the 'video' extra (imageio, imageio-ffmpeg)")
    import json

    from rerun.chunk import RrdReader

    from exo_mj.record import TIMELINE
    from exo_mj.render import video_recording_path

    out = tmp_path / "run"
    argv = ["run", "--experiment", "set3", "--duration", "2", "--out", str(out)]
    assert cli_main([*argv, "--video", str(out / "run.mp4"), "--width", "160", "--height", "120"]) == 0
    rid = json.loads((out / "result.json").read_text())["outputs"]["rerun"]["recording_id"]
    assert len(rid) == 36
    rrd = video_recording_path(out / "run.mp4")
    assert rrd == out / "run.video.rrd" and rrd.is_file()
    rows = sum(c.num_rows for c in RrdReader(rrd).stream() if not c.is_static and TIMELINE in c.timeline_names)
    assert abs(rows - 60) <= 1
