"""How the kernel runs: its AOT build when one of this very source exists, else numba's JIT, else
plain Python (docs/ARCHITECTURE.md), and the decorators every kernel module uses (:func:`_jit`,
:func:`_jit_entry`). The source tag and numba's cache directory cover every module of the package:
numba's own cache checks only the file a function is in, and the jitted functions of one module
compile in those of another.
"""

from __future__ import annotations

import hashlib
import importlib
import os
from collections.abc import Callable
from typing import Any, cast

import numpy as np

AOT_MODULE = "teleop.shared.model._kernel_compiled"  # the entry points' AOT build (``make kernel``), beside this file


HERE = os.path.dirname(os.path.abspath(__file__))
MODEL_DIR = os.path.dirname(HERE)  # where the AOT build lies


def _sources() -> list[str]:
    """The package's modules, in a fixed order (what the tag and the cache directory cover)."""
    return sorted(os.path.join(HERE, f) for f in os.listdir(HERE) if f.endswith(".py"))


def _source_tag() -> int:
    """What an AOT build must match (60 bits): the SHA-256 of the package's modules, numpy's version
    and this CPU."""
    digest = hashlib.sha256()
    for path in _sources():
        with open(path, "rb") as f:
            digest.update(os.path.basename(path).encode() + b"\0" + f.read())
    digest.update(f"numpy {np.__version__}".encode())
    try:
        with open("/proc/cpuinfo", "rb") as f:
            cpu = [ln for ln in f.read().splitlines() if ln.startswith((b"model name", b"flags"))][:2]
    except OSError:
        cpu = []
    import platform

    digest.update(b"\n".join(cpu) + platform.machine().encode())
    return int(digest.hexdigest()[:15], 16)


_SOURCE_TAG = _source_tag()  # once, at import: a build made later tags the code this process compiled


def _flag(name: str) -> bool:
    return os.environ.get(name, "") not in ("", "0")


def _load_aot() -> Any:
    """The AOT module when it exists, is allowed (``TELEOP_NO_NUMBA``, ``TELEOP_NO_AOT`` unset) and
    was built from this very source; None otherwise."""
    if _flag("TELEOP_NO_NUMBA") or _flag("TELEOP_NO_AOT"):
        return None
    try:
        module = importlib.import_module(AOT_MODULE)
        return module if module.source_tag() == _SOURCE_TAG else None
    except Exception:  # noqa: BLE001 - no build, a broken one, a stranger of that name: the JIT serves
        return None


def _load_numba() -> Any:
    """numba, its cache kept per source tag (``__pycache__/numba-<tag>`` unless ``NUMBA_CACHE_DIR`` is
    set): an edit of any kernel module then compiles afresh, as numba's own check would not see one
    of another module; None when numba is absent, not allowed or not needed (the AOT build serves)."""
    if _flag("TELEOP_NO_NUMBA") or _aot is not None:
        return None
    os.environ.setdefault("NUMBA_CACHE_DIR", os.path.join(HERE, "__pycache__", f"numba-{_SOURCE_TAG:015x}"))
    try:
        import numba
    except ImportError:
        return None
    return numba


_aot = _load_aot()
_numba = _load_numba()
COMPILED: bool = _numba is not None or _aot is not None  # False: plain Python
MODE: str = "aot" if _aot is not None else "jit" if _numba is not None else "python"  # docs/ARCHITECTURE.md

COLD_COMPILE_S = 6.0  # s: a cold compile of the entry points on the project's 2-core VM, rounded up


def _jit(func: Callable[..., Any]) -> Callable[..., Any]:
    """The inner functions: ``numba.njit(cache=True, _nrt=False)`` when numba imports, else the function.

    No reference counting (none allocates; every array is the caller's): on ``run_scenario``
    (paper-law2, 35 s) its atomic counts took 42 % of the run, 0.33 s with them, 0.19 s without.
    """
    if _numba is None:
        return func
    return _numba.njit(cache=True, _nrt=False)(func)


_AOT_EXPORTS: dict[str, tuple[str, Callable[..., Any]]] = {}  # name: (numba signature, Python source)


def _jit_entry(signature: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """The entry points called from Python (they allocate their scratch): numba's JIT, the AOT build's
    function of the same name, or the function itself. ``signature`` (numba's, e.g. ``"void(f8[:],
    f8)"``) is what the AOT build exports; it checks no argument (another dtype or dimension gives
    wrong numbers or a crash), so callers pass float64 / int64 arrays of the declared dimensions.
    """

    def decorate(func: Callable[..., Any]) -> Callable[..., Any]:
        _AOT_EXPORTS[func.__name__] = (signature, func)
        if _aot is not None:
            return cast(Callable[..., Any], getattr(_aot, func.__name__))
        if _numba is None:
            return func
        return cast(Callable[..., Any], _numba.njit(cache=True)(func))

    return decorate
