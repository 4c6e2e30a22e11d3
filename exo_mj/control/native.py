"""The fused cascade updates of :mod:`exo_mj.control.fused`, compiled by numba.

Nothing here restates a control law.  numba compiles the *same* functions that the Python
path calls (the ``*_law`` functions of the control modules, the nominal-model functions and
the projection), so the native and the Python path give bit-identical commands
(tests/test_control_native.py).  One call per sample replaces the Python call layers of the
generic cascade, which cost about as much as the plant's hydraulics over the physics steps of
a sample.

Caching works as for the native plugin (:mod:`exo_mj.jit`): compiled with ``cache=True``; the
wrappers close over :data:`SOURCE_DIGEST`, the code digest of exactly the laws they inline,
which numba puts into the cache key, so an edit of any law recompiles them and an edit of a
docstring does not.  Needs numba (``pip install 'exo-mj[fast]'``).
"""

from __future__ import annotations

import numba

from exo_mj import params
from exo_mj.control import force_loop, fused, motion_loops, nominal, projection, reference_filter
from exo_mj.jit import code_digest, compile_cached, compile_signature, register_jitable

#: Compiled code calls these through their plain Python names, as the Python path does.
LAWS = (
    params.chamber_volumes,
    projection.proj_scalar,
    projection.projected_update,
    nominal.chamber_volumes,
    nominal.omega_n_sq,
    nominal.sigma_phi2,
    nominal.valve_gain,
    force_loop.force_loop_law,
    reference_filter.filter_law,
    motion_loops.pid_law,
    motion_loops.arc_law,
    fused.cascade_arc_law,
    fused.cascade_pid_law,
)
register_jitable(LAWS)

#: Key of the laws' code, closed over by the compiled wrappers (their cache key).
SOURCE_DIGEST = code_digest(LAWS)

_arc_law = fused.cascade_arc_law
_pid_law = fused.cascade_pid_law


def _make(source_digest: int):
    def cascade_arc(s, f_hm_nm, q_rad, p1_pa, p2_pa, x1d, x1d_dot, pf, pr, pm, n):
        if source_digest < 0:  # never true; ties the compiled code to the laws' code
            s[0] = 1.0
        return _arc_law(s, f_hm_nm, q_rad, p1_pa, p2_pa, x1d, x1d_dot, pf, pr, pm, n)

    def cascade_pid(s, f_hm_nm, q_rad, qdot_rad_s, x1d, x1d_dot, pf, pr, pm):
        if source_digest < 0:
            s[0] = 1.0
        return _pid_law(s, f_hm_nm, q_rad, qdot_rad_s, x1d, x1d_dot, pf, pr, pm)

    def jit(cache):
        return numba.njit(cache=cache)

    return compile_cached(jit, cascade_arc), compile_cached(jit, cascade_pid)


#: The compiled fused updates (compiled, or loaded from numba's cache, on first call).
cascade_arc, cascade_pid = _make(SOURCE_DIGEST)


_VEC = numba.types.float64[::1]
_F64 = numba.types.float64
#: The argument types a CascadeController passes (state and parameter vectors, float inputs).
ARC_SIGNATURE = (_VEC, _F64, _F64, _F64, _F64, _F64, _F64, _VEC, _VEC, _VEC, _VEC)
PID_SIGNATURE = (_VEC, _F64, _F64, _F64, _F64, _F64, _VEC, _VEC, _VEC)

_READY: set[tuple] = set()


def compiled_law(arc: bool):
    """The compiled fused update for C2/C3 (``arc``) or C1, compiled for the types a
    CascadeController passes or loaded from numba's cache, once per process."""
    law, sig = (cascade_arc, ARC_SIGNATURE) if arc else (cascade_pid, PID_SIGNATURE)
    if sig not in _READY:
        compile_signature(law, sig)  # not with NUMBA_DISABLE_JIT=1 (then a plain function)
        _READY.add(sig)
    return law


def warm_up() -> None:
    """Compile or load both fused updates (the start-up cost, paid once per process)."""
    compiled_law(True)
    compiled_law(False)
