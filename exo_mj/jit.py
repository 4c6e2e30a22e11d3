"""numba in one place: whether it is there, whether it loads, and how code is compiled and cached.

Both native paths use this module: the hydraulic plugin (:mod:`exo_mj.fastpath`) and the fused
controller (:mod:`exo_mj.control.native`).  Importing it never imports numba, so the Python
paths run without numba installed.

Cache keys.  numba keys a cached function on its own bytecode and on the file that defines it,
but not on the functions it inlines from other files.  A native wrapper therefore closes over
:func:`code_digest` of exactly the functions it compiles, which numba puts into its key (the
hash of a function's closure variables).  The digest is taken from each function's syntax tree
without docstrings, plus the values of the module constants it reads (numba freezes globals
into the machine code), so editing a docstring or a comment does not recompile, while any
change of a compiled function's code or of a constant it reads does.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import importlib.util
import inspect
import textwrap
import types
import warnings
from collections.abc import Callable, Iterable
from typing import Any

from . import signals


def numba_available() -> bool:
    """Whether numba is installed (without importing it)."""
    return importlib.util.find_spec("numba") is not None


def native_usable() -> bool:
    """Whether the native paths can be used: numba installed *and* loading.

    A numba that is installed but broken (e.g. an llvmlite that does not match it) gives False
    and one warning per process, and everything runs on the Python paths (same results, slower).
    """
    return numba_available() and _numba_loads()


@functools.lru_cache(maxsize=1)
def _numba_loads() -> bool:
    try:
        import llvmlite.binding  # noqa: F401
        import numba  # noqa: F401
        import numba.extending  # noqa: F401
    except Exception as exc:
        warnings.warn(
            f"exo_mj: numba is installed but failed to load ({type(exc).__name__}: {exc}); "
            "using the Python plugin and controller (same results, slower)",
            RuntimeWarning,
            stacklevel=3,
        )
        return False
    return True


_uncached: list[str] = []  #: functions numba could not cache (no writable cache directory)


def compile_cached(decorate: Callable[[bool], Callable], py_func: Callable) -> Any:
    """``decorate(cache=True)(py_func)``, or uncached (warning once) if no cache dir is writable.

    ``decorate`` maps ``cache`` to a numba decorator, e.g. ``lambda cache: numba.njit(cache=cache)``.
    """
    try:
        with signals.held():  # numba swallows a KeyboardInterrupt raised in its callbacks
            return decorate(cache=True)(py_func)
    except RuntimeError as exc:  # numba: "cannot cache function ...: no locator available"
        if not _uncached:
            warnings.warn(
                f"exo_mj: numba cannot cache ({exc}); compiling in memory, so every process "
                "pays the full compile time. Set NUMBA_CACHE_DIR to a writable directory.",
                stacklevel=2,
            )
        _uncached.append(py_func.__name__)
        with signals.held():
            return decorate(cache=False)(py_func)


def compile_signature(dispatcher: Any, signature: tuple) -> None:
    """Compile (or load from the cache) ``dispatcher`` for ``signature`` now; a no-op on a plain
    function (NUMBA_DISABLE_JIT=1).  A stop request during it is acted on at its end: numba's
    compiler swallows a KeyboardInterrupt raised in its callbacks."""
    if hasattr(dispatcher, "compile"):
        with signals.held():
            dispatcher.compile(signature)


_JITABLE: set[Callable] = set()


def register_jitable(funcs: Iterable[Callable]) -> None:
    """Let compiled code call each of ``funcs`` by its plain Python name (once per function).

    The kernels and laws call each other as plain Python functions; registering them lets
    numba compile those calls.  Registering a function twice would give numba two identical
    overloads, so a function shared by both native paths is registered only once.
    """
    from numba.extending import register_jitable as _register

    for f in funcs:
        if f not in _JITABLE:
            _register(f)
            _JITABLE.add(f)


# -- cache keys -------------------------------------------------------------------------------
_CONSTANT_TYPES = (bool, int, float, complex, str, bytes, type(None))


def _without_docstrings(tree: ast.AST) -> ast.AST:
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                if isinstance(body[0].value.value, str):
                    node.body = body[1:] or [ast.Pass()]
    return tree


def _names_read(code: types.CodeType) -> set[str]:
    names = set(code.co_names)
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            names |= _names_read(const)
    return names


def _is_constant(value: Any) -> bool:
    if isinstance(value, tuple):
        return all(_is_constant(v) for v in value)
    return isinstance(value, _CONSTANT_TYPES)


def code_digest(funcs: Iterable[Callable]) -> int:
    """A 56-bit key of the code of ``funcs``: their syntax trees without docstrings and comments,
    and the values of the module-level constants they read (see the module docstring)."""
    h = hashlib.sha256()
    for f in funcs:
        tree = _without_docstrings(ast.parse(textwrap.dedent(inspect.getsource(f))))
        h.update(f"{f.__module__}.{f.__qualname__}\n".encode())
        h.update(ast.dump(tree).encode())
        glob = f.__globals__
        for name in sorted(_names_read(f.__code__)):
            if name in glob and _is_constant(glob[name]):
                h.update(f"\n{name}={glob[name]!r}".encode())
    return int.from_bytes(h.digest()[:7], "little")
