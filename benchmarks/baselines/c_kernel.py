"""The C kernel (kernels/formation_rk4.c): built at benchmark time with gcc, loaded with ctypes.

Compiled for the scenario's dimensions (-DNF -DNX -DNM -DNS) with
``gcc -O3 -march=native -fopenmp``; OpenMP spreads blocks of runs over the threads
(``OMP_NUM_THREADS`` or ``threads=``). When no C compiler exists, :func:`available`
returns the reason and the benchmark skips this entry.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["CKernel", "available", "compile_kernel"]

SOURCE = Path(__file__).resolve().parent.parent / "kernels" / "formation_rk4.c"
FLAGS = ["-O3", "-march=native", "-mprefer-vector-width=512", "-fopenmp", "-fPIC", "-shared"]


def available() -> str | None:
    """None when gcc (or $CC) is usable, else the reason it is not."""
    cc = os.environ.get("CC", "gcc")
    if shutil.which(cc) is None:
        return f"no C compiler ({cc!r} not found on PATH)"
    return None


def compile_kernel(N, n, m, s, block=16, build_dir=None) -> Path:
    """Compile the kernel for these dimensions; returns the shared library's path."""
    cc = os.environ.get("CC", "gcc")
    defs = [f"-DNF={N}", f"-DNX={n}", f"-DNM={m}", f"-DNS={s}", f"-DBL={block}"]
    tag = hashlib.sha1((SOURCE.read_text() + " ".join(FLAGS + defs)).encode()).hexdigest()[:12]
    build = Path(build_dir or Path(tempfile.gettempdir()) / "formjax_bench_build")
    build.mkdir(parents=True, exist_ok=True)
    lib = build / f"formation_rk4_{N}_{n}_{m}_{s}_{block}_{tag}.so"
    if not lib.exists():
        tmp = lib.with_suffix(f".{os.getpid()}.tmp")
        cmd = [cc, *FLAGS, *defs, str(SOURCE), "-o", str(tmp), "-lm"]
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            raise RuntimeError(f"compiling the C kernel failed:\n{' '.join(cmd)}\n{res.stderr}")
        os.replace(tmp, lib)
    return lib


class CKernel:
    """ctypes wrapper of ``fj_rk4`` for one problem."""

    def __init__(self, p, block=16, build_dir=None):
        self.p = p
        self.path = compile_kernel(p.N, p.n, p.m, p.s, block, build_dir)
        self.lib = ctypes.CDLL(str(self.path))
        self.lib.fj_rk4.restype = None
        dp = ctypes.POINTER(ctypes.c_double)
        self.lib.fj_rk4.argtypes = [
            dp,
            ctypes.c_long,
            dp,
            ctypes.c_double,
            ctypes.c_long,
            ctypes.c_long,
            ctypes.c_long,
            dp,
            dp,
            dp,
        ]
        self.lib.fj_fma_peak.restype = ctypes.c_double
        self.lib.fj_fma_peak.argtypes = [ctypes.c_long]
        self.lib.fj_params_size.restype = ctypes.c_size_t
        self.lib.fj_set_threads.argtypes = [ctypes.c_int]
        self.lib.fj_dim.restype = ctypes.c_int
        if self.lib.fj_dim() != p.dim:
            raise RuntimeError("C kernel dimension mismatch")
        parts = [
            p.A,
            p.B,
            p.B @ p.F,
            p.S_true,
            p.S,
            p.Lo,
            p.K,
            p.F,
            p.S @ p.Lo - p.Lo @ p.A,
            p.Lo @ p.B @ p.K,
            p.L1,
            p.L2,
            [p.c, p.gamma],
        ]
        self.params = np.ascontiguousarray(np.concatenate([np.ravel(a) for a in parts]))
        if self.params.nbytes != self.lib.fj_params_size():
            raise RuntimeError("C kernel parameter struct size mismatch")

    def tables(self, h, n_steps):
        """d(t) and v(t) at t = j h / 2, j = 0 .. 2 n_steps (shared by every run)."""
        p = self.p
        ts = 0.5 * h * np.arange(2 * n_steps + 1)
        d, dd = p.formation(ts[:, None])
        v = (dd - d @ p.A.T) @ p.Bbar.T
        return (
            np.ascontiguousarray(d.reshape(len(ts), -1)),
            np.ascontiguousarray(v.reshape(len(ts), -1)),
        )

    def bounds(self, y0s, h, tables=None, threads=None):
        """Ultimate bounds of ``y0s (R, dim)`` with RK4 at step h (h must divide obs_dt)."""
        p = self.p
        if threads is not None:
            self.lib.fj_set_threads(int(threads))
        n_steps = round(p.horizon / h)
        every = round(p.obs_dt / h)
        start = round((p.horizon - p.tail) / h)
        dtab, vtab = tables if tables is not None else self.tables(h, n_steps)
        y0s = np.ascontiguousarray(y0s, dtype=np.float64)
        out = np.empty(len(y0s))
        dp = lambda a: a.ctypes.data_as(ctypes.POINTER(ctypes.c_double))  # noqa: E731
        self.lib.fj_rk4(
            dp(self.params),
            len(y0s),
            dp(y0s),
            h,
            n_steps,
            start,
            every,
            dp(dtab),
            dp(vtab),
            dp(out),
        )
        return out

    def fma_peak(self, iters=50_000_000, threads=None):
        """Measured peak flop/s of independent vector FMA chains on all OpenMP threads."""
        import time

        if threads is not None:
            self.lib.fj_set_threads(int(threads))
        t = time.perf_counter()
        flops = self.lib.fj_fma_peak(iters)
        return flops / (time.perf_counter() - t)
