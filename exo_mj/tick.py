"""The simulation loop of :mod:`exo_mj.sim` with each sample's work in one compiled call.

Per sample the loop of :func:`exo_mj.sim.simulate` places the human, samples the sensors,
updates the controller, saturates and delays the command, records a row and steps the
physics.  Here everything but the physics step runs in one numba call per sample
(:func:`_tick`); the physics stays MuJoCo's, ``mj_step`` ts/dt times per sample, with the
native hydraulic plugin.  Without poses the samples between two progress calls (at most
:data:`CHUNK_SAMPLES`) run as one compiled call, :func:`_ticks`, which calls MuJoCo's C
``mj_step`` itself (:func:`exo_mj.fastpath.mj_step_at`): no Python between samples.  The arithmetic is the readable path's, operation by
operation, so the trajectories are bit-identical (tests/test_tick.py):

* sensors: the encoder count is round-half-even, ``rint(q/res)·res``, as Python's ``round``;
  the velocity filter is v ← a·v + (1 − a)·(q_m − q_m,prev)/ts; the noise is drawn up front
  from the run's Generator with the same calls in the same order as
  :class:`~exo_mj.sensors.SensorSuite` (blocks of ``NOISE_BLOCK`` × 3 standard normals);
* controller: the fused laws of :mod:`exo_mj.control.fused` (cascade) or the motion laws
  (Set1 tracking), the same functions the Python path calls; x1d(t) and the tracking
  reference(t), functions of t alone, are called in Python once per sample before the run, in
  sample order, with the sampling instants the loop would pass;
* the command: non-finite → SimulationDiverged, saturation to ±valve_limit, the delay line as
  a ring of ``delay_samples`` commands (zeros first), as :meth:`Plant.hold`;
* the row: :class:`~exo_mj.plant.PlantTruth`, the measurement and the diagnostics, in the
  column order of :meth:`TrajectoryBuffer.for_run`;
* the divergence check after the physics step and its message are :meth:`Plant.advance`'s.

It runs only for the built-in loops (:func:`supported`): a :class:`CascadeController` on its
fused native path or a :class:`TrackingController` with the built-in ARC or PID motion loop,
the human as a motion source, the native plugin, and numba loading.  Anything else (any other
or user-written controller, the impedance human, the Python plugin or controller, no numba)
runs the readable loop of :mod:`exo_mj.sim`.  Poses for the 3D view are copied in Python after
the compiled call, as the readable loop does.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np

from . import jit
from .control.cascade import CascadeController, TrackingController
from .control.force_loop import zero_x1d
from .control.fused import DIAGNOSTIC_NAMES, N_STATE, S_MOTION, cascade_arc_law, cascade_pid_law
from .control.motion_loops import ARCMotionLoop, PIDFeedforwardLoop, arc_law, pid_law
from .hydraulics import cylinder_torque_kernel, param_vector
from .measurement import Measurement
from .plant import Plant, PlantTruth, SimulationDiverged
from .sensors import NOISE_BLOCK
from .trajectory import TrajectoryBuffer

# Laws of the compiled tick (I[I_LAW]).
LAW_CASCADE_ARC, LAW_CASCADE_PID, LAW_TRACK_ARC, LAW_TRACK_PID = range(4)

# Mode bits of one compiled call, done in this order: check the state after the previous
# sample's physics steps (Plant.advance's check); sample the sensors; update the controller,
# hold the command and record the row.
CHECK, MEASURE, CONTROL = 4, 1, 2
# Results of one compiled call.
OK, DIVERGED, BAD_COMMAND = 0, 1, 2

# Integer vector I: MjData indices, layout and counters.
(I_KQ, I_KD, I_HQ, I_HD, I_ACT, I_CYL, I_SETTLE, I_LAW, I_DELAY, I_RING, I_ROWS) = range(11)
# Offsets into W of the law parameters: force loop, filter, motion loop, nominal model,
# hydraulics (cylinder torque), end.
(I_PF, I_PR, I_PM, I_NV, I_PRM, I_END) = range(11, 17)
N_I = 17

# Float vector W: constants, sensor state, the current sample, controller state, the last
# diagnostics, the delay ring, then the law parameters (offsets I[I_PF:I_END+1]).
(W_TS, W_RES, W_A, W_NF, W_NP, W_STIFF, W_VLIM, W_PMAX, W_QPREV, W_V, W_U, W_BAD_U) = range(12)
W_SAMPLED = 12  #: 7 values: t, q, q_h, F_hm, P1, P2, x_v
W_MEAS = 19  #: 6 values: the Measurement
W_S = 25  #: N_STATE values: the fused controller state
W_DIAG = W_S + N_STATE  #: N_DIAG values: the last diagnostics
N_TRUTH = len(PlantTruth._fields)  #: row columns: the ground truth, then
N_MEAS = len(Measurement._fields) - 1  #: the measurement but its time stamp, then
N_DIAG = len(DIAGNOSTIC_NAMES)  #: the diagnostics
N_ROW = N_TRUTH + N_MEAS + N_DIAG
W_RINGBUF = W_DIAG + N_DIAG  #: delay_samples values

# Columns of the per-sample input table `seq`: t_k, q_h(t_k), its rate, (x1d, ẋ1d) for the
# cascade or (x2d, ẋ2d) for tracking, and the standard normals of the force and pressure noise.
N_SEQ = 8


def _tick(mode, g, qpos, qvel, act, ctrl, I, W, seq, rows):  # noqa: E741
    """The ``mode`` parts of sample ``g`` (settling samples first).  Returns OK; DIVERGED
    when the state after the previous sample's steps fails the check (then nothing else is
    done); BAD_COMMAND when the controller's command is not finite (then it is in W[W_BAD_U]
    and nothing is held or recorded)."""
    ts = W[W_TS]
    if mode & CHECK:
        qn, qdn, pmax = qpos[I[I_KQ]], qvel[I[I_KD]], W[W_PMAX]
        if not (math.isfinite(qn) and math.isfinite(qdn) and act[I[I_ACT]] < pmax and act[I[I_ACT] + 1] < pmax):
            return DIVERGED
    if mode & MEASURE:
        t, qh = seq[g, 0], seq[g, 1]
        qpos[I[I_HQ]] = qh
        qvel[I[I_HD]] = seq[g, 2]
        q = qpos[I[I_KQ]]
        a = I[I_ACT]
        p1, p2, xv = act[a], act[a + 1], act[a + 2]
        f = W[W_STIFF] * (qh - q)
        res = W[W_RES]
        qm = np.rint(q / res) * res
        v_raw = (qm - W[W_QPREV]) / ts
        v = W[W_A] * W[W_V] + (1.0 - W[W_A]) * v_raw
        W[W_V] = v
        W[W_QPREV] = qm
        m = W_SAMPLED
        W[m], W[m + 1], W[m + 2], W[m + 3], W[m + 4], W[m + 5], W[m + 6] = t, q, qh, f, p1, p2, xv
        m = W_MEAS
        W[m], W[m + 1], W[m + 2] = t, qm, v
        W[m + 3] = f + W[W_NF] * seq[g, 5]
        W[m + 4] = p1 + W[W_NP] * seq[g, 6]
        W[m + 5] = p2 + W[W_NP] * seq[g, 7]
    if not mode & CONTROL:
        return OK
    m = W_MEAS
    qm, v, fm, p1m, p2m = W[m + 1], W[m + 2], W[m + 3], W[m + 4], W[m + 5]
    s = W[W_S : W_S + N_STATE]
    pf, pr = W[I[I_PF] : I[I_PR]], W[I[I_PR] : I[I_PM]]
    pm, nv = W[I[I_PM] : I[I_NV]], W[I[I_NV] : I[I_PRM]]
    ra, rb = seq[g, 3], seq[g, 4]
    law = I[I_LAW]
    nan = math.nan
    if law == LAW_CASCADE_ARC:
        d = cascade_arc_law(s, fm, qm, p1m, p2m, ra, rb, pf, pr, pm, nv)
    elif law == LAW_CASCADE_PID:
        d = cascade_pid_law(s, fm, qm, v, ra, rb, pf, pr, pm)
    elif law == LAW_TRACK_ARC:
        th_e = s[S_MOTION]
        z2, u_raw, u, th_next = arc_law(qm, ra, rb, p1m, p2m, th_e, pm, nv)
        s[S_MOTION] = th_next
        d = (nan, nan, nan, ra, rb, z2, nan, nan, th_e, u_raw, u)
    else:
        z2, u_raw, u, integral = pid_law(qm, v, ra, rb, s[S_MOTION], pm)
        s[S_MOTION] = integral
        d = (nan, nan, nan, ra, rb, z2, nan, nan, nan, u_raw, u)
    j = W_DIAG
    W[j], W[j + 1], W[j + 2], W[j + 3], W[j + 4], W[j + 5] = d[0], d[1], d[2], d[3], d[4], d[5]
    W[j + 6], W[j + 7], W[j + 8], W[j + 9], W[j + 10] = d[6], d[7], d[8], d[9], d[10]
    u = d[10]
    if not math.isfinite(u):
        W[W_BAD_U] = u
        return BAD_COMMAND
    vlim = W[W_VLIM]
    u = vlim if u > vlim else (-vlim if u < -vlim else u)
    n_delay = I[I_DELAY]
    if n_delay > 0:
        r = I[I_RING]
        u, W[W_RINGBUF + r] = W[W_RINGBUF + r], u
        I[I_RING] = r + 1 if r + 1 < n_delay else 0
    ctrl[I[I_CYL]] = u
    W[W_U] = u
    k = g - I[I_SETTLE]
    if k >= 0:
        m = W_SAMPLED
        p1, p2 = W[m + 4], W[m + 5]
        row = rows[k]
        row[0], row[1], row[2], row[3], row[4] = W[m], W[m + 1], qvel[I[I_KD]], W[m + 2], W[m + 3]
        row[5], row[6], row[7], row[8] = p1, p2, u, W[m + 6]
        row[9] = cylinder_torque_kernel(p1, p2, W[I[I_PRM] : I[I_END]])
        for i in range(N_MEAS):
            row[N_TRUTH + i] = W[W_MEAS + 1 + i]
        for i in range(N_DIAG):
            row[N_TRUTH + N_MEAS + i] = W[W_DIAG + i]
        I[I_ROWS] = k + 1
    return OK


#: Samples per compiled chunk of :func:`_ticks` at most: a Ctrl-C waits for one chunk (a few ms).
CHUNK_SAMPLES = 256

#: MuJoCo's mj_step for compiled code (exo_mj.fastpath.mj_step_at), bound by compiled_ticks().
mj_step_at: Any = None


def _ticks(
    g0,
    g1,
    mode,
    nstep,
    m_addr,
    d_addr,
    qpos,
    qvel,
    act,
    ctrl,
    I,
    W,
    seq,
    rows,
    P,
    xpos,
    xquat,
    sxpos,
    bpos,
    bquat,
    spos,
):  # noqa: E741, E501
    """Samples g0 … g1 − 1, each a :func:`_tick` with ``mode``, then (if P[0]) the poses of the
    bodies P[2 : 2 + P[1]] and the sites after them into row g − P[-1] of ``bpos``, ``bquat``,
    ``spos`` (Plant.poses_into), then its ``nstep`` physics steps (MuJoCo's own mj_step, as
    ``mujoco.mj_step(m, d, nstep=nstep)`` calls it); returns (result, sample) of the first
    sample whose call failed, or (OK, g1)."""
    nb = P[1]
    for g in range(g0, g1):
        code = _tick(mode, g, qpos, qvel, act, ctrl, I, W, seq, rows)
        if code != OK:
            return code, g
        if P[0]:
            k = g - P[P.size - 1]
            for j in range(nb):
                b = P[2 + j]
                for c in range(3):
                    bpos[k, j, c] = xpos[b, c]
                for c in range(4):
                    bquat[k, j, c] = xquat[b, c]
            for j in range(P.size - 3 - nb):
                site = P[2 + nb + j]
                for c in range(3):
                    spos[k, j, c] = sxpos[site, c]
        for _ in range(nstep):
            mj_step_at(m_addr, d_addr)
    return OK, g1


_compiled: Any = None
_compiled_ticks: Any = None


def compiled_tick() -> Callable:
    """The compiled :func:`_tick` (compiled, or loaded from numba's cache, once per process)."""
    global _compiled
    if _compiled is None:
        import numba

        # Importing these registers the laws and kernels that _tick calls with numba.
        from .control import native as native_ctrl
        from .fastpath import SOURCE_DIGEST as PLUGIN_DIGEST

        jit.register_jitable((_tick,))
        digest = jit.code_digest((_tick,)) ^ native_ctrl.SOURCE_DIGEST ^ PLUGIN_DIGEST
        compiled = _make(digest, numba)
        vec, mat, ivec = numba.types.float64[::1], numba.types.float64[:, ::1], numba.types.int64[::1]
        i64 = numba.types.int64
        jit.compile_signature(compiled, (i64, i64, vec, vec, vec, vec, ivec, vec, mat, mat))
        _compiled = compiled
    return _compiled


def compiled_ticks() -> Callable | None:
    """The compiled :func:`_ticks` (once per process), or None if compiled code cannot call
    MuJoCo's mj_step here (then :func:`run` calls ``mujoco.mj_step`` per sample)."""
    global _compiled_ticks, mj_step_at
    if _compiled_ticks is None:
        import numba

        from . import fastpath

        if not fastpath.MJ_STEP_AVAILABLE:
            _compiled_ticks = False
            return None
        compiled_tick()  # registers _tick and what it calls
        mj_step_at = fastpath.mj_step_at
        jit.register_jitable((_ticks,))
        digest = jit.code_digest((_ticks, _tick)) ^ fastpath.SOURCE_DIGEST
        body = _ticks

        def ticks(g0, g1, mode, nstep, ma, da, qpos, qvel, act, ctrl, I, W, seq, rows, P, xp, xq, sx, bp, bq, sp):  # noqa: E741
            if digest < 0:  # never true; ties the cache to the code of the loop
                W[0] = 0.0
            return body(g0, g1, mode, nstep, ma, da, qpos, qvel, act, ctrl, I, W, seq, rows, P, xp, xq, sx, bp, bq, sp)

        compiled = jit.compile_cached(lambda cache: numba.njit(cache=cache), ticks)
        vec, mat, ivec = numba.types.float64[::1], numba.types.float64[:, ::1], numba.types.int64[::1]
        cube, i64 = numba.types.float64[:, :, ::1], numba.types.int64
        jit.compile_signature(
            compiled,
            (
                i64,
                i64,
                i64,
                i64,
                i64,
                i64,
                vec,
                vec,
                vec,
                vec,
                ivec,
                vec,
                mat,
                mat,
                ivec,
                mat,
                mat,
                mat,
                cube,
                cube,
                cube,
            ),
        )
        _compiled_ticks = compiled
    return _compiled_ticks or None


def _make(source_digest: int, numba):
    body = _tick

    def tick(mode, g, qpos, qvel, act, ctrl, I, W, seq, rows):  # noqa: E741
        if source_digest < 0:  # never true; ties the cache to the code of the tick and its laws
            W[0] = 0.0
        return body(mode, g, qpos, qvel, act, ctrl, I, W, seq, rows)

    return jit.compile_cached(lambda cache: numba.njit(cache=cache), tick)


def supported(plant: Plant, controller: Any) -> bool:
    """Whether the compiled tick can run this plant and controller (module docstring)."""
    if plant.native_plugin is False or plant._muscle is not None or not jit.native_usable():
        return False
    if type(controller) is CascadeController:
        fused = controller._fused
        return fused is not None and fused.native
    if type(controller) is TrackingController:
        return type(controller.motion_loop) in (ARCMotionLoop, PIDFeedforwardLoop)
    return False


class TickRun:
    """The arrays of the compiled loop for one reset :class:`Plant` and its controller (see :func:`run`)."""

    def __init__(self, plant: Plant, controller: Any, buf: TrajectoryBuffer, n_ticks: int, n_settle: int) -> None:
        if buf.column_names[:N_TRUTH] != PlantTruth._fields or len(buf.column_names) != N_ROW:
            raise ValueError(f"the compiled tick writes {N_ROW} columns, the buffer has {buf.column_names}")
        if tuple(controller.diagnostic_names) != DIAGNOSTIC_NAMES:
            raise ValueError("the compiled tick records the built-in diagnostics only")
        self.plant, self.controller, self.buf = plant, controller, buf
        n_total = n_settle + n_ticks
        d = plant.data
        self.qpos, self.qvel, self.act, self.ctrl = d.qpos, d.qvel, d.act, d.ctrl
        suite = plant._measure.__self__
        sp = suite.params
        ts, k0 = plant.sample_time_s, plant._k0
        times = [(k - k0) * ts for k in range(n_total)]  # Plant.measure's sampling instants
        seq = np.empty((n_total, N_SEQ))
        seq[:, 0] = times
        seq[:, 1] = plant._qh[:n_total]
        seq[:, 2] = plant._qh_vel[:n_total]
        none = np.zeros(0)
        if type(controller) is CascadeController:
            f = controller._fused
            ref = f.force_loop.x1d
            law = LAW_CASCADE_ARC if f.arc else LAW_CASCADE_PID
            params = [*f.params] + ([] if f.arc else [none])
        else:
            ref = controller.reference
            ml = controller.motion_loop
            arc = type(ml) is ARCMotionLoop
            law = LAW_TRACK_ARC if arc else LAW_TRACK_PID
            params = [none, none, ml.law_params, ml.nominal.vector if arc else none]
        if ref is zero_x1d:  # the default; its values are (0.0, 0.0)
            seq[:, 3:5] = 0.0
        else:  # the calls the readable loop makes, in its order
            seq[:, 3:5] = [tuple(map(float, ref(t))) for t in times]
        blocks = -(-n_total // NOISE_BLOCK)  # SensorSuite's draws, in its order
        noise = np.concatenate([suite.rng.standard_normal((NOISE_BLOCK, 3)) for _ in range(blocks)])
        seq[:, 5:8] = noise[:n_total]
        self.seq = seq
        params.append(param_vector(plant.km.hyd))
        p0 = W_RINGBUF + max(plant.delay_samples, 1)
        offsets = p0 + np.cumsum([0] + [len(p) for p in params])
        W = np.zeros(offsets[-1])
        W[p0:] = np.concatenate([np.asarray(p, dtype=np.float64) for p in params])
        W[W_TS], W[W_RES], W[W_A] = ts, suite._res, suite._a
        W[W_NF], W[W_NP], W[W_STIFF] = sp.force_noise_nm, sp.pressure_noise_pa, plant._stiff
        W[W_VLIM], W[W_PMAX], W[W_QPREV], W[W_V] = plant._vlim, plant._pmax, suite._q_prev, suite._v
        self.W = W
        km = plant.km
        ids = km.plugin_ids
        self.I = np.zeros(N_I, dtype=np.int64)
        self.I[: I_CYL + 1] = (km.knee_qpos, km.knee_dof, km.human_qpos, km.human_dof, ids.act_adr, ids.cylinder)
        self.I[I_SETTLE], self.I[I_LAW], self.I[I_DELAY] = n_settle, law, plant.delay_samples
        self.I[I_PF : I_END + 1] = offsets
        self.rows = np.zeros((n_ticks, N_ROW))
        self.tick = compiled_tick()
        self.started = False  # whether the controller was reset and updated
        self.args = (self.qpos, self.qvel, self.act, self.ctrl, self.I, self.W, self.seq, self.rows)

    def first(self, g: int) -> int:
        """Sample ``g`` with the controller's reset from its measurement in between."""
        tick, args = self.tick, self.args
        tick(MEASURE, g, *args)
        self.started = True
        meas = Measurement._make(self.W[W_MEAS : W_MEAS + 6].tolist())
        c = self.controller
        c.reset(meas)
        if type(c) is CascadeController:
            self.W[W_S : W_S + N_STATE] = c._fused.s
        else:
            self.W[W_S + S_MOTION] = c.state[0]
        return tick(CONTROL, g, *args)

    def finish(self) -> int:
        """Copy the rows into the recorder and the state into the controller; rows recorded."""
        n_rows = int(self.I[I_ROWS])
        self.buf.extend(self.rows[:n_rows])
        c = self.controller
        if self.started:
            diag = tuple(self.W[W_DIAG : W_DIAG + N_DIAG].tolist())
            if type(c) is CascadeController:
                c._fused.s[:] = self.W[W_S : W_S + N_STATE]
                c._fused.values = diag
            else:
                c.state = type(c.state)(float(self.W[W_S + S_MOTION]))
                c._diag = dict(zip(DIAGNOSTIC_NAMES, diag))
        return n_rows

    def error(self, code: int, g: int) -> SimulationDiverged:
        """The readable loop's exception for a failure of sample ``g``: its command
        (BAD_COMMAND) or the state after its physics steps (DIVERGED)."""
        p = self.plant
        if code == BAD_COMMAND:
            t = (g - p._k0) * p.sample_time_s
            return SimulationDiverged(f"controller returned u = {self.W.item(W_BAD_U)} at t = {t:.4f} s")
        # DIVERGED: Plant.advance's message
        qn, qdn = self.qpos.item(p._kq), self.qvel.item(p._kd)
        a, pmax = p._a, p._pmax
        p1n, p2n = self.act.item(a), self.act.item(a + 1)
        t_next = (g - p._k0) * p.sample_time_s + p.sample_time_s
        return SimulationDiverged(
            f"plant diverged at t = {t_next:.4f} s: q = {qn:.6g} rad, "
            f"qdot = {qdn:.6g} rad/s, P1 = {p1n:.6g} Pa, P2 = {p2n:.6g} Pa "
            f"(limit {pmax:g} Pa), u = {self.W.item(W_U):.4g}"
        )


def run(
    plant: Plant,
    controller: Any,
    buf: TrajectoryBuffer,
    n_ticks: int,
    n_settle: int,
    record_poses: bool,
    progress: Callable[[float], None] | None,
) -> tuple[str, str, int, int]:
    """The loop of :func:`exo_mj.sim.simulate` on a reset, entered plant, with its statuses,
    messages, progress calls and partial trajectories; returns (status, message, settling
    samples done, rows recorded) as the readable loop leaves them.

    Sample g's call first checks the state after sample g − 1's physics steps; a failure
    found there counts as sample g − 1's, as in the readable loop, where Plant.advance raises.
    """
    r = TickRun(plant, controller, buf, n_ticks, n_settle)
    tick, args, first = r.tick, r.args, r.first
    model, data, nstep, step = plant._model, plant.data, plant.substeps, mujoco.mj_step
    check_all = CHECK | MEASURE | CONTROL
    poses = plant.poses_into if record_poses else None
    status, message, k, settled = "completed", "ok", 0, 0
    every = max(1, n_ticks // 100)
    ticks = compiled_ticks()
    if ticks is not None:
        return _run_chunked(r, ticks, n_ticks, n_settle, progress, every, record_poses)
    try:
        for settled in range(n_settle):  # unrecorded, the human still at q_h(0)
            code = first(settled) if settled == 0 else tick(check_all, settled, *args)
            if code == DIVERGED:  # found after the previous sample's steps: that sample failed
                settled -= 1
            if code:
                raise r.error(code, settled)
            step(model, data, nstep=nstep)
        if n_settle and tick(CHECK, n_settle, *args):
            settled = n_settle - 1
            raise r.error(DIVERGED, settled)
        settled = n_settle
        for k in range(n_ticks):
            g = n_settle + k
            code = first(g) if g == 0 else tick(check_all if k else MEASURE | CONTROL, g, *args)
            if code:
                raise r.error(code, g - 1 if code == DIVERGED else g)
            if poses is not None:
                poses(*buf.pose_slots(k))
            step(model, data, nstep=nstep)
            if progress is not None and k % every == 0:
                if tick(CHECK, g + 1, *args):  # progress only after a sample that passed
                    raise r.error(DIVERGED, g)
                progress(k / n_ticks)
        if tick(CHECK, n_settle + n_ticks, *args):
            raise r.error(DIVERGED, n_settle + n_ticks - 1)
    except SimulationDiverged as exc:
        status, message = "failed", str(exc) + ("" if settled == n_settle else " (during the settling pre-roll)")
    except KeyboardInterrupt:
        t_now = k * plant.sample_time_s if settled == n_settle else (settled - n_settle) * plant.sample_time_s
        status, message = "interrupted", f"interrupted by the user at t = {t_now:.3f} s"
    return status, message, settled, r.finish()


def _run_chunked(
    r: TickRun,
    ticks: Callable,
    n_ticks: int,
    n_settle: int,
    progress: Callable[[float], None] | None,
    every: int,
    record_poses: bool,
) -> tuple[str, str, int, int]:
    """:func:`run` with the samples between two progress calls (at most :data:`CHUNK_SAMPLES`),
    their poses and their physics steps in one compiled call each: the same calls of
    :func:`_tick` in the same order, the same copies and mj_step calls, so the same bits,
    statuses, messages and progress calls.  The first sample of each stage keeps its own call,
    as in :func:`run`.  A Ctrl-C is acted on when the chunk it arrives in ends."""
    plant, tick, args, first, buf = r.plant, r.tick, r.args, r.first, r.buf
    model, data, nstep = plant._model, plant.data, plant.substeps
    m_addr, d_addr = int(model._address), int(data._address)
    check_all = CHECK | MEASURE | CONTROL
    status, message, k, settled = "completed", "ok", 0, 0
    bids = np.asarray(plant.km.body_ids, dtype=np.int64).ravel()
    sids = np.asarray(plant.km.site_ids, dtype=np.int64).ravel()
    dest = buf.pose_arrays()
    empty = np.zeros((0, 0, 0))

    def pose_args(on: bool) -> tuple:
        flags = np.array([int(on), bids.size, *bids, *sids, n_settle], dtype=np.int64)
        return (flags, data.xpos, data.xquat, data.site_xpos, *(dest if on else (empty,) * 3))

    no_poses, with_poses = pose_args(False), pose_args(record_poses)

    def chunk(g0: int, g1: int, poses: tuple) -> None:
        code, g = ticks(g0, g1, check_all, nstep, m_addr, d_addr, *args, *poses)
        if code:
            raise _Failed(code, g - 1 if code == DIVERGED else g)

    try:
        try:
            if n_settle:  # unrecorded, the human still at q_h(0)
                code = first(0)
                if code:
                    raise _Failed(code, 0)
                mujoco.mj_step(model, data, nstep=nstep)
                g = 1
                while g < n_settle:
                    settled = g
                    g1 = min(n_settle, g + CHUNK_SAMPLES)
                    chunk(g, g1, no_poses)
                    g = g1
                settled = n_settle - 1
                if tick(CHECK, n_settle, *args):
                    raise _Failed(DIVERGED, n_settle - 1)
            settled = n_settle
            if n_ticks:
                g = n_settle
                code = first(g) if g == 0 else tick(MEASURE | CONTROL, g, *args)
                if code:
                    raise _Failed(code, g)
                if record_poses:
                    plant.poses_into(*buf.pose_slots(0))
                mujoco.mj_step(model, data, nstep=nstep)
                if progress is not None:
                    if tick(CHECK, g + 1, *args):
                        raise _Failed(DIVERGED, g)
                    progress(0.0)
            k = 1
            while k < n_ticks:
                # up to and including the next sample with a progress call (k % every == 0)
                stop = n_ticks if progress is None else min(n_ticks, -(-k // every) * every + 1)
                stop = min(stop, k + CHUNK_SAMPLES)
                chunk(n_settle + k, n_settle + stop, with_poses)
                k = stop
                last = k - 1
                if progress is not None and last % every == 0:
                    if tick(CHECK, n_settle + last + 1, *args):
                        raise _Failed(DIVERGED, n_settle + last)
                    k = last  # the readable loop's k while its progress call runs
                    progress(last / n_ticks)
                    k = last + 1
            if tick(CHECK, n_settle + n_ticks, *args):
                raise _Failed(DIVERGED, n_settle + n_ticks - 1)
        except _Failed as failed:
            if failed.sample < n_settle:
                settled = failed.sample
            raise r.error(failed.code, failed.sample) from None
    except SimulationDiverged as exc:
        status, message = "failed", str(exc) + ("" if settled == n_settle else " (during the settling pre-roll)")
    except KeyboardInterrupt:
        # A stop that arrives inside a chunk is raised when the chunk returns: the time is that
        # of the last row the chunk recorded (k is the readable loop's between chunks).
        k = max(k, int(r.I[I_ROWS]) - 1)
        t_now = k * plant.sample_time_s if settled == n_settle else (settled - n_settle) * plant.sample_time_s
        status, message = "interrupted", f"interrupted by the user at t = {t_now:.3f} s"
    return status, message, settled, r.finish()


class _Failed(Exception):
    """A compiled call's failure code and the sample it counts for (inside _run_chunked)."""

    def __init__(self, code: int, sample: int) -> None:
        super().__init__(code, sample)
        self.code, self.sample = code, sample
