"""Native hydraulic plugin: the kernels of :mod:`exo_mj.hydraulics`, compiled by numba.

Nothing here restates an equation.  numba compiles the *same* function objects that the
Python plugin calls (``hydraulics.KERNELS``), and two small ``@cfunc`` callbacks, installed
with ``mujoco.set_mjcb_act_dyn``/``set_mjcb_act_bias``, do only the memory traffic that
``HydraulicPlugin._act_dyn``/``_act_bias`` do in Python.  MuJoCo then calls native code
directly, so a physics step costs about what a raw ``mj_step`` costs (docs/notes.md §3).

How the callbacks reach their data
    MuJoCo 4.0.1's bindings accept a ctypes function pointer as a callback (``SetCallback``
    in ``python/mujoco/callbacks.cc`` tests ``isinstance(h, ctypes._CFuncPtr)`` and installs
    its address without a Python trampoline); a numba cfunc's ``.ctypes`` is one.  The
    callback signature is ``mjtNum (*)(const mjModel*, const mjData*, int)``.  The callbacks
    read their state from one process-wide context table (two numpy arrays, below) with one
    slot per bound ``mjData``, which its plugin fills on ``__enter__`` and clears on
    ``__exit__``: the parameter vector of its model, dt, the torque handed from act_dyn to
    act_bias, the address of the ``mjData`` (``MjData._address``) and the addresses of the
    elements of ``act``, ``act_dot``, ``qpos``, ``qvel``, ``ctrl``, ``qfrc_passive``, ``qfrc_bias``
    and ``qfrc_applied`` they use.  A callback
    finds the slot of its ``d`` by address (the slot of the previous callback first, so one
    comparison when a single data is stepped); one for an ``mjData`` without a slot touches
    nothing and is counted, like the Python plugin.  Nothing else is shared, so any number of
    ``mjData`` (up to :data:`N_SLOTS`), of any models, step side by side, each bit for bit as
    alone.  The compiled code finds the table through two named external symbols that are bound to the
    arrays' addresses with ``llvmlite.binding.add_symbol`` at import, so the machine code holds
    no addresses and can be cached on disk.

Caching
    Everything is compiled with ``cache=True`` through :func:`exo_mj.jit.compile_cached`
    (numba's ``__pycache__`` next to the source, or the user-wide cache if that is read-only;
    without any writable cache we compile in memory and warn).  numba invalidates a cached
    function only when *its own* file or bytecode changes; the callbacks live here but inline
    the kernels of ``hydraulics.py``, so they close over :data:`SOURCE_DIGEST`, the
    :func:`exo_mj.jit.code_digest` of exactly those kernels, which numba puts into the cache
    key.  An edit of the equations therefore recompiles the callbacks; an edit of a docstring
    does not.

This module needs numba (``pip install 'exo-mj[fast]'``); :func:`exo_mj.model.make_plugin`
falls back to the Python plugin without it.
"""

from __future__ import annotations

import functools
from typing import ClassVar, NamedTuple

import llvmlite.binding as llvm
import mujoco
import numba
import numpy as np
from llvmlite import ir
from numba import carray, types
from numba.extending import intrinsic

from . import hydraulics as hy
from .hydraulics import HydraulicPlugin, PluginIds
from .jit import code_digest, compile_cached, register_jitable
from .params import HydraulicParams

# -- the kernels, compiled ---------------------------------------------------------------------
# register_jitable lets compiled code call a kernel through its plain Python name (as the
# kernels call each other); njit gives the same function a compiled entry point callable
# from Python (used by the tests and for the "njit from a Python loop" route).
register_jitable(hy.KERNELS)

#: Compiled entry point of each kernel, by name (lazily compiled on first call).
compiled: dict[str, numba.core.registry.CPUDispatcher] = {
    f.__name__: compile_cached(lambda cache: numba.njit(cache=cache), f) for f in hy.KERNELS
}

# -- the context block -------------------------------------------------------------------------
# One slot per bound mjData, in two process-wide arrays; a header in front of the integer one.
N_SLOTS = 1024  #: how many mjData the native plugins can serve at the same time
# Header (integers).
H_USED = 0  #: slots [0, H_USED) may be in use (one past the highest slot ever bound, lowered on unbind)
H_LAST = 1  #: the slot the last callback found (tried first: act_bias follows act_dyn on the same data)
H_FOREIGN = 2  #: callbacks for an mjData no slot is bound to, since import (never reset)
H_DIGEST = 3  #: SOURCE_DIGEST of the callbacks the table was filled for
N_HEADER = 4
# Integer part of a slot: addresses and ids.
C_DATA = 0  #: address of the bound mjData (0 = free slot)
C_ACT = 1  #: &d->act[act_adr]          ([P1, P2, x_v])
C_ACT_DOT = 2  #: &d->act_dot[act_adr]
C_QPOS = 3  #: &d->qpos[knee qpos]
C_QVEL = 4  #: &d->qvel[knee dof]
C_CTRL = 5  #: &d->ctrl[cylinder]
C_CYLINDER = 6  #: actuator id of the cylinder
C_FRICTION = 7  #: actuator id of the friction term
C_PASSIVE = 8  #: &d->qfrc_passive[knee dof]
C_BIAS = 9  #: &d->qfrc_bias[knee dof]
C_APPLIED = 10  #: &d->qfrc_applied[knee dof]
N_CTX_INT = 11
# Float part of a slot: the parameter vector (hydraulics.I_* indices), then:
F_DT = hy.N_PARAMS  #: physics time step [s]
F_TAU = hy.N_PARAMS + 1  #: the step's τ_cyl [N·m], written by act_dyn, returned by act_bias
F_INERTIA = hy.N_PARAMS + 2  #: M + dt·B of the knee [kg·m²] (HydraulicPlugin.step_inertia_kgm2)
F_FRICTION = hy.N_PARAMS + 3  #: the step's Coulomb term [N·m], written by act_dyn, returned by act_bias
N_CTX_FLOAT = hy.N_PARAMS + 4

_CTX_INT = np.zeros(N_HEADER + N_SLOTS * N_CTX_INT, dtype=np.int64)
_CTX_FLOAT = np.zeros(N_SLOTS * N_CTX_FLOAT, dtype=np.float64)
_SYM_INT = "exo_mj_fastpath_ctx_int"
_SYM_FLOAT = "exo_mj_fastpath_ctx_float"
llvm.add_symbol(_SYM_INT, _CTX_INT.ctypes.data)
llvm.add_symbol(_SYM_FLOAT, _CTX_FLOAT.ctypes.data)


def _symbol_pointer(name: str, ty: types.Type):
    """An intrinsic returning the address of the external symbol ``name`` as CPointer(ty)."""

    @intrinsic
    def _ptr(typingctx):
        sig = types.CPointer(ty)()

        def codegen(context, builder, signature, args):
            llty = context.get_value_type(ty)
            gv = builder.module.globals.get(name)
            if gv is None:
                gv = ir.GlobalVariable(builder.module, llty, name=name)
                gv.linkage = "external"
            return builder.bitcast(gv, context.get_value_type(signature.return_type))

        return sig, codegen

    return _ptr


_ctx_int = _symbol_pointer(_SYM_INT, types.int64)
_ctx_float = _symbol_pointer(_SYM_FLOAT, types.float64)


@intrinsic
def _address(typingctx, ptr):
    """The integer value of a void pointer."""
    sig = types.int64(ptr)

    def codegen(context, builder, signature, args):
        return builder.ptrtoint(args[0], ir.IntType(64))

    return sig, codegen


@intrinsic
def _f64_at(typingctx, addr):
    """An int64 address as CPointer(float64)."""
    sig = types.CPointer(types.float64)(addr)

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], context.get_value_type(signature.return_type))

    return sig, codegen


# -- MuJoCo's mj_step, callable from compiled code ---------------------------------------------
def _mujoco_function_address(name: str) -> int:
    """Address of the C function ``name`` of the libmujoco that the bindings loaded (0 if absent)."""
    import ctypes
    from pathlib import Path

    libs = sorted(Path(mujoco.__file__).parent.glob("libmujoco.so*")) + sorted(
        Path(mujoco.__file__).parent.glob("libmujoco*.dylib")
    )
    for lib in libs:
        try:
            return int(ctypes.cast(getattr(ctypes.CDLL(str(lib)), name), ctypes.c_void_p).value or 0)
        except (OSError, AttributeError):
            continue
    return 0


_SYM_MJ_STEP = "exo_mj_fastpath_mj_step"
#: Whether compiled code can call MuJoCo's mj_step (exo_mj.tick's chunked loop needs it).
MJ_STEP_AVAILABLE = bool(_mj_step_addr := _mujoco_function_address("mj_step"))
if MJ_STEP_AVAILABLE:
    llvm.add_symbol(_SYM_MJ_STEP, _mj_step_addr)


@intrinsic
def mj_step_at(typingctx, model_address, data_address):
    """``mj_step(m, d)`` of the mjModel and mjData at these int64 addresses (``._address``):
    the C function the bindings' ``mujoco.mj_step`` calls, by a named external symbol so that
    the machine code holds no address and can be cached."""
    sig = types.void(types.int64, types.int64)

    def codegen(context, builder, signature, args):
        i8p = ir.IntType(8).as_pointer()
        fnty = ir.FunctionType(ir.VoidType(), [i8p, i8p])
        fn = builder.module.globals.get(_SYM_MJ_STEP)
        if fn is None:
            fn = ir.Function(builder.module, fnty, name=_SYM_MJ_STEP)
        builder.call(fn, [builder.inttoptr(args[0], i8p), builder.inttoptr(args[1], i8p)])
        return context.get_dummy_value()

    return sig, codegen


# -- the callbacks -----------------------------------------------------------------------------
#: mjtNum (*)(const mjModel* m, const mjData* d, int id): mjcb_act_dyn and mjcb_act_bias.
CALLBACK_SIGNATURE = types.float64(types.voidptr, types.voidptr, types.int32)

#: Key of the kernels' code, closed over by the callbacks so that it is part of their cache key.
SOURCE_DIGEST = code_digest(hy.KERNELS)


class Callbacks(NamedTuple):
    """The two native callbacks; ``.ctypes`` of each is what ``mujoco.set_mjcb_*`` installs."""

    act_dyn: numba.core.ccallback.CFunc
    act_bias: numba.core.ccallback.CFunc


def _find_slot(ci, addr: int) -> int:
    """The slot bound to the mjData at ``addr``, or −1: the last slot found first, then a scan."""
    last = ci[H_LAST]
    if ci[N_HEADER + last * N_CTX_INT + C_DATA] == addr:
        return last
    for s in range(ci[H_USED]):
        if ci[N_HEADER + s * N_CTX_INT + C_DATA] == addr:
            ci[H_LAST] = s
            return s
    return -1


register_jitable((_find_slot,))


def _make_callbacks(source_digest: int) -> Callbacks:
    def act_dyn(m, d, act_id):
        """HydraulicPlugin._act_dyn: act_dot of [P1, P2, x_v] from the step, stash the step's τ_cyl."""
        ci = carray(_ctx_int(), (N_HEADER + N_SLOTS * N_CTX_INT,))
        s = _find_slot(ci, _address(d))
        if s < 0 or ci[H_DIGEST] != source_digest:
            ci[H_FOREIGN] += 1
            return 0.0
        si = N_HEADER + s * N_CTX_INT
        if act_id != ci[si + C_CYLINDER]:
            return 0.0
        cf = carray(_ctx_float(), (N_SLOTS * N_CTX_FLOAT,))[s * N_CTX_FLOAT : (s + 1) * N_CTX_FLOAT]
        act = carray(_f64_at(ci[si + C_ACT]), (3,))
        act_dot = carray(_f64_at(ci[si + C_ACT_DOT]), (3,))
        qdot = _f64_at(ci[si + C_QVEL])[0]
        friction = hy.friction_torque_kernel(qdot, cf)
        cf[F_FRICTION] = friction
        other = _f64_at(ci[si + C_PASSIVE])[0] - _f64_at(ci[si + C_BIAS])[0] + _f64_at(ci[si + C_APPLIED])[0] + friction
        r1, r2, rv, tau = hy.actuator_update_kernel(
            _f64_at(ci[si + C_QPOS])[0],
            qdot,
            _f64_at(ci[si + C_CTRL])[0],
            act[0],
            act[1],
            act[2],
            cf[F_DT],
            cf[F_INERTIA],
            other,
            cf,
        )
        act_dot[0] = r1
        act_dot[1] = r2
        act_dot[2] = rv
        cf[F_TAU] = tau
        return 0.0

    def act_bias(m, d, act_id):
        """HydraulicPlugin._act_bias: the step's τ_cyl for the cylinder, its Coulomb term for the friction actuator."""
        ci = carray(_ctx_int(), (N_HEADER + N_SLOTS * N_CTX_INT,))
        s = _find_slot(ci, _address(d))
        if s < 0 or ci[H_DIGEST] != source_digest:
            ci[H_FOREIGN] += 1
            return 0.0
        si = N_HEADER + s * N_CTX_INT
        cf = carray(_ctx_float(), (N_SLOTS * N_CTX_FLOAT,))[s * N_CTX_FLOAT : (s + 1) * N_CTX_FLOAT]
        if act_id == ci[si + C_CYLINDER]:
            return cf[F_TAU]
        if act_id == ci[si + C_FRICTION]:
            return cf[F_FRICTION]
        return 0.0

    def build(cache):
        return lambda f: numba.cfunc(CALLBACK_SIGNATURE, cache=cache)(f)

    return Callbacks(compile_cached(build, act_dyn), compile_cached(build, act_bias))


@functools.lru_cache(maxsize=1)
def callbacks() -> Callbacks:
    """The compiled callbacks (compiled, or loaded from numba's cache, on the first call)."""
    return _make_callbacks(SOURCE_DIGEST)


def warm_up() -> None:
    """Compile or load everything the native plugin needs (the start-up cost, paid once)."""
    callbacks()


# -- the plugin --------------------------------------------------------------------------------
def _element_address(arr: np.ndarray, index: int, count: int = 1) -> int:
    """Address of ``arr[index]``, checking that ``arr[index : index + count]`` is plain float64 memory."""
    if arr.dtype != np.float64 or not arr.flags.c_contiguous or not (0 <= index and index + count <= arr.size):
        raise ValueError(f"expected a contiguous float64 MjData buffer holding elements [{index}, {index + count})")
    return arr.ctypes.data + index * arr.itemsize


def _slot_data(slot: int) -> int:
    return int(_CTX_INT[N_HEADER + slot * N_CTX_INT + C_DATA])


class FastHydraulicPlugin(HydraulicPlugin):
    """:class:`~exo_mj.hydraulics.HydraulicPlugin` with native callbacks: same API, same semantics.

    Each bound plugin fills one slot of the context table (up to :data:`N_SLOTS` at a time);
    the callbacks, installed while any native plugin is bound, find the slot of the ``d``
    they are called for.  Constructing a plugin compiles or loads the callbacks (:func:`warm_up`).
    """

    kind: ClassVar[str] = "native"

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, hp: HydraulicParams, ids: PluginIds):
        super().__init__(model, data, hp, ids)
        if not hasattr(data, "_address"):
            raise RuntimeError("these mujoco bindings do not expose MjData._address; use the Python plugin")
        self._callbacks = callbacks()
        self._slot = -1

    @classmethod
    def _foreign_now(cls) -> int:
        return int(_CTX_INT[H_FOREIGN])

    def _install(self) -> None:
        ids, d = self.ids, self.data
        # The C_DATA entry of every slot (one strided view; a Python scan of 1024 slots took 3 ms).
        free = np.flatnonzero(_CTX_INT[N_HEADER + C_DATA :: N_CTX_INT][:N_SLOTS] == 0)
        if free.size == 0:
            raise RuntimeError(f"the native hydraulic plugin serves at most {N_SLOTS} MjData at a time")
        s = int(free[0])
        si = N_HEADER + s * N_CTX_INT
        cf = _CTX_FLOAT[s * N_CTX_FLOAT : (s + 1) * N_CTX_FLOAT]
        cf[: hy.N_PARAMS] = self._prm
        cf[F_DT] = self.dt_s
        cf[F_TAU] = 0.0
        cf[F_FRICTION] = 0.0
        _CTX_INT[si + C_ACT] = _element_address(d.act, ids.act_adr, 3)
        _CTX_INT[si + C_ACT_DOT] = _element_address(d.act_dot, ids.act_adr, 3)
        _CTX_INT[si + C_QPOS] = _element_address(d.qpos, ids.qpos_adr)
        _CTX_INT[si + C_QVEL] = _element_address(d.qvel, ids.dof_adr)
        _CTX_INT[si + C_CTRL] = _element_address(d.ctrl, ids.cylinder)
        _CTX_INT[si + C_PASSIVE] = _element_address(d.qfrc_passive, ids.dof_adr)
        _CTX_INT[si + C_BIAS] = _element_address(d.qfrc_bias, ids.dof_adr)
        _CTX_INT[si + C_APPLIED] = _element_address(d.qfrc_applied, ids.dof_adr)
        cf[F_INERTIA] = self.step_inertia_kgm2
        _CTX_INT[si + C_CYLINDER] = ids.cylinder
        _CTX_INT[si + C_FRICTION] = ids.friction
        _CTX_INT[H_DIGEST] = SOURCE_DIGEST
        _CTX_INT[si + C_DATA] = int(d._address)  # last: the slot is complete before a callback can find it
        _CTX_INT[H_USED] = max(int(_CTX_INT[H_USED]), s + 1)
        self._slot = s
        if HydraulicPlugin.bound_count() == 1:  # the first native plugin: install the callbacks
            mujoco.set_mjcb_act_dyn(self._callbacks.act_dyn.ctypes)
            mujoco.set_mjcb_act_bias(self._callbacks.act_bias.ctypes)

    def _uninstall(self) -> None:
        s, self._slot = self._slot, -1
        if s >= 0:
            _CTX_INT[N_HEADER + s * N_CTX_INT : N_HEADER + (s + 1) * N_CTX_INT] = 0
            used = int(_CTX_INT[H_USED])
            while used > 0 and _slot_data(used - 1) == 0:
                used -= 1
            _CTX_INT[H_USED] = used
        if HydraulicPlugin.bound_count() == 0:
            mujoco.set_mjcb_act_dyn(None)
            mujoco.set_mjcb_act_bias(None)


def _set_foreign(value: int) -> None:
    _CTX_INT[H_FOREIGN] = value


hy._FOREIGN_COUNTERS.append((FastHydraulicPlugin._foreign_now, _set_foreign))
