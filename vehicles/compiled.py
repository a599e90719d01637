"""casadi functions as compiled C: built once per machine, cached, called through the buffer interface.

The one place where the project turns a casadi ``Function`` into C (the batched physics,
the leader's P1 model, the followers' P2/P3 step data, the onboard P4's condensing). A
function is C-generated, compiled with the system C compiler into a per-user cache
directory and loaded back with ``casadi.external``; ``-ffp-contract=off`` keeps the
compiler from fusing multiply-adds, so the compiled code computes what the Python
equations compute, bit for bit. Without a compiler, or when a compile fails, the casadi
virtual machine evaluates the same expression graph (slower, the same numbers) and a
warning says so.

Two ways to find a cached build:

- :func:`compiled` keys it by the hash of the generated C source (generating it costs a
  few tens of ms for a large function);
- :func:`compiled_cached` keys it by the caller's description of what it builds (its
  ``spec``: the parameters, as a ``repr``) together with the source text of the packages
  that build it and the versions of casadi, numpy and scipy, so a later run loads the
  ``.so`` without building the expression graph at all.

:class:`BufferCall` calls a function through casadi's buffer interface on fixed numpy
arrays, which costs about a microsecond per call instead of ~100 us for ``Function.__call__``.
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import logging
import os
import shutil
import signal
import subprocess
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import casadi as cs
import numpy as np

__all__ = ["compiled", "compiled_cached", "default_cache_dir", "BufferCall"]

log = logging.getLogger(__name__)

_CFLAGS = ("-O2", "-ffp-contract=off", "-fPIC", "-shared")
_COMPILE_TIMEOUT_S = 300.0


def default_cache_dir() -> str:
    """Where compiled functions are kept between runs (per user, in the temp dir)."""
    return os.path.join(tempfile.gettempdir(), f"mavswarm-compiled-{os.getuid()}")


def _compiler() -> str | None:
    return shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")


def _run_compiler(cmd: list[str], timeout_s: float) -> None:
    """Run the C compiler in its own process group; on a timeout end the whole group (the
    driver's ``cc1`` child too: ``subprocess.run`` would only kill the driver)."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        _out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise
    if proc.returncode != 0:
        raise subprocess.CalledProcessError(proc.returncode, cmd, stderr=err)


def _generate(fn: cs.Function, tmp: str) -> str:
    """Write ``fn`` as C into ``tmp``; returns the source's path."""
    c_name = f"{fn.name()}.c"
    cg = cs.CodeGenerator(c_name, {"with_header": False})
    cg.add(fn)
    cg.generate(tmp + os.sep)
    return os.path.join(tmp, c_name)


def _compile_into(src: str, so_path: str, tmp: str, cc: str) -> None:
    tmp_so = os.path.join(tmp, "out.so")
    _run_compiler([cc, *_CFLAGS, src, "-o", tmp_so, "-lm"], _COMPILE_TIMEOUT_S)
    os.replace(tmp_so, so_path)  # atomic: concurrent builders never see half a file
    log.info("compiled %s", so_path)


def _build(fn: cs.Function, cache_dir: str, cc: str) -> cs.Function:
    os.makedirs(cache_dir, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=cache_dir) as tmp:
        src = _generate(fn, tmp)
        with open(src, "rb") as fh:
            digest = hashlib.sha256(fh.read() + " ".join(_CFLAGS).encode()).hexdigest()[:16]
        so_path = os.path.join(cache_dir, f"{fn.name()}_{digest}.so")
        if not os.path.exists(so_path):
            _compile_into(src, so_path, tmp, cc)
    return cs.external(fn.name(), so_path)


_FAILURES = (OSError, subprocess.SubprocessError, RuntimeError)


def compiled(fn: cs.Function, cache_dir: str | None = None, *, enabled: bool = True) -> tuple[cs.Function, bool]:
    """``fn`` compiled (cached by its C source), or ``fn`` itself when that is off or
    impossible; and whether it is compiled."""
    if not enabled:
        return fn, False
    cc = _compiler()
    if cc is None:
        log.warning("no C compiler found: %s runs in the casadi VM (slower, same results)", fn.name())
        return fn, False
    try:
        return _build(fn, cache_dir or default_cache_dir(), cc), True
    except _FAILURES as exc:
        log.warning("compiling %s failed (%s): it runs in the casadi VM (slower, same results)", fn.name(), exc)
        return fn, False


@functools.cache
def _packages_digest(packages: tuple[str, ...]) -> str:
    """The source text of every module of ``packages``, and the numeric libraries' versions."""
    import scipy

    h = hashlib.sha256()
    for name in (cs.CasadiMeta.version(), np.__version__, scipy.__version__, *_CFLAGS):
        h.update(name.encode() + b"\0")
    for pkg in packages:
        root = Path(importlib.import_module(pkg).__file__ or "").parent
        for path in sorted(root.rglob("*.py")):
            h.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes())
    return h.hexdigest()


def compiled_cached(name: str, spec: object, build: Callable[[], cs.Function], *,
                    packages: Sequence[str] = ("vehicles", "gcs.control"), cache_dir: str | None = None,
                    enabled: bool = True) -> tuple[cs.Function, bool]:
    """The function ``build()`` returns (named ``name``), compiled and cached under ``spec``.

    ``spec`` must determine ``build()``'s result together with the code of ``packages``
    (its ``repr`` is hashed with their source). A cache hit loads the ``.so`` without calling
    ``build``; without a compiler, or when compiling fails, ``build()`` runs in the VM.
    """
    cc = _compiler() if enabled else None
    if cc is None:
        if enabled:
            log.warning("no C compiler found: %s runs in the casadi VM (slower, same results)", name)
        return build(), False
    cache_dir = cache_dir or default_cache_dir()
    key = hashlib.sha256((_packages_digest(tuple(packages)) + name + repr(spec)).encode()).hexdigest()[:16]
    so_path = os.path.join(cache_dir, f"{name}_k{key}.so")
    try:
        if not os.path.exists(so_path):
            fn = build()
            if fn.name() != name:
                raise ValueError(f"compiled_cached: build() made {fn.name()!r}, not {name!r}")
            os.makedirs(cache_dir, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=cache_dir) as tmp:
                _compile_into(_generate(fn, tmp), so_path, tmp, cc)
        return cs.external(name, so_path), True
    except _FAILURES as exc:
        log.warning("compiling %s failed (%s): it runs in the casadi VM (slower, same results)", name, exc)
        return build(), False


class BufferCall:
    """``fn`` bound to fixed numpy arrays: write ``args``, call, read ``res`` (all float64, flat).

    ``call(*arrays)`` copies each given array into ``args`` first (flattened) and returns
    ``res``; with no arrays it calls on what ``args`` already hold.
    """

    def __init__(self, fn: cs.Function) -> None:
        buf: Any
        buf, self.trigger = fn.buffer()  # ``trigger()``: evaluate on what ``args`` hold
        self._buf = buf
        self.fn = fn
        self.args = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self.res = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        for i, a in enumerate(self.args):
            self._buf.set_arg(i, a.data)  # a memoryview of the array's own memory
        for i, r in enumerate(self.res):
            self._buf.set_res(i, r.data)

    def bind_arg(self, i: int, array: np.ndarray) -> None:
        """Read argument ``i`` from ``array`` (float64, contiguous, its size) from now on (e.g.
        another function's result: chained calls share their buffers)."""
        if array.dtype != np.float64 or array.size != self.args[i].size or not array.flags.c_contiguous:
            raise ValueError(f"{self.fn.name()}: argument {i} needs a contiguous float64 array of {self.args[i].size}")
        self._buf.set_arg(i, array.data)
        self.args[i] = array

    def bind_res(self, i: int, array: np.ndarray) -> None:
        """Write result ``i`` into ``array`` (float64, contiguous, its size) from now on."""
        if array.dtype != np.float64 or array.size != self.res[i].size or not array.flags.c_contiguous:
            raise ValueError(f"{self.fn.name()}: result {i} needs a contiguous float64 array of {self.res[i].size}")
        self._buf.set_res(i, array.data)
        self.res[i] = array

    def __call__(self, *arrays: np.ndarray) -> list[np.ndarray]:
        for dst, src in zip(self.args, arrays):
            dst[:] = src.reshape(-1)
        self.trigger()
        return self.res
