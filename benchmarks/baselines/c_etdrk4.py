"""The C kernel of formjax's exponential scheme (kernels/formation_etdrk4.c), via ctypes.

formjax computes the ETDRK4 matrices, the particular solution and the output offsets once
(:meth:`formjax.engine.BatchEngine.prepare`, no start-up phase); the kernel integrates
exactly that discrete system in C, so the two differ only in how the arithmetic is
executed. Built at benchmark time with the flags of :mod:`benchmarks.baselines.c_kernel`.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from .c_kernel import FLAGS, available

__all__ = ["CExpKernel", "available"]

SOURCE = Path(__file__).resolve().parent.parent / "kernels" / "formation_etdrk4.c"


def _build(defs, build_dir=None) -> Path:
    cc = os.environ.get("CC", "gcc")
    tag = hashlib.sha1((SOURCE.read_text() + " ".join(FLAGS + defs)).encode()).hexdigest()[:12]
    build = Path(build_dir or Path(tempfile.gettempdir()) / "formjax_bench_build")
    build.mkdir(parents=True, exist_ok=True)
    lib = build / f"formation_etdrk4_{tag}.so"
    if not lib.exists():
        tmp = lib.with_suffix(f".{os.getpid()}.tmp")
        cmd = [cc, *FLAGS, *defs, str(SOURCE), "-o", str(tmp), "-lm"]
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            raise RuntimeError(f"compiling the C kernel failed:\n{' '.join(cmd)}\n{res.stderr}")
        os.replace(tmp, lib)
    return lib


class CExpKernel:
    """ETDRK4 at step ``h`` for the benchmark problem ``p`` (formjax's matrices)."""

    def __init__(self, p, h, block=8, build_dir=None, dense_output="exact"):
        import jax

        from formjax.engine import BatchEngine, EngineOptions

        opts = EngineOptions(
            horizon=p.horizon,
            tail=p.tail,
            obs_dt=p.obs_dt,
            dt=h,
            integrator="exp",
            warmup=0.0,
            dense_output=dense_output,
        )
        eng = BatchEngine(p.system, opts)
        (ph,) = eng.phases
        tb = jax.device_get(jax.jit(eng.prepare)(p.params))
        N, n, _m, _s = eng.dims
        self.ne, self.q, self.ko = N * n, eng.q, ph.k_obs
        st = tb.steps[0]
        self.W_lin, self.Q_T, self.W_c, self.W_new = (
            np.ascontiguousarray(a) for a in (st.W_lin, st.Q_T, st.W_c, st.W_new)
        )
        herm = ph.k_obs > 1 and ph.hermite
        # the engine's maps of the formation error e (the first of each pair)
        W_e = st.W_dense[0] if ph.k_obs > 1 else tb.C_T[0]
        self.W_e = np.ascontiguousarray(W_e)
        # Hermite weights: the engine's first-step (cubic) and later (quintic) tables
        from formjax.engine import _HERMITE_CUBIC, _HERMITE_QUINTIC

        k = max(ph.k_obs, 2)
        self.H = np.ascontiguousarray(np.stack([_HERMITE_CUBIC[k], _HERMITE_QUINTIC[k]]))
        self.yp = np.ascontiguousarray(tb.yp_rows)
        self.off = np.ascontiguousarray(np.asarray(tb.out_offset)[:, : self.ne])
        self.m_half = round(h / 2 / eng.fine_dt)
        self.n_steps = round(p.horizon / h)
        self.j_tail = opts.tail_start
        self.gamma = float(tb.gamma)
        self.dim = eng.D
        defs = [
            f"-DDIM={eng.D}",
            f"-DNR={eng.r}",
            f"-DNE={self.ne}",
            f"-DKO={ph.k_obs}",
            f"-DBL={block}",
            f"-DHERM={int(herm)}",
        ]
        self.path = _build(defs, build_dir)
        self.lib = ctypes.CDLL(str(self.path))
        dp = ctypes.POINTER(ctypes.c_double)
        L = ctypes.c_long
        self.lib.fj_etdrk4.restype = None
        self.lib.fj_etdrk4.argtypes = [
            L,
            dp,
            dp,
            dp,
            dp,
            dp,
            dp,
            dp,
            dp,
            L,
            dp,
            L,
            L,
            ctypes.c_double,
            dp,
        ]
        self.lib.fj_set_threads.argtypes = [ctypes.c_int]
        if self.lib.fj_dim() != self.dim:
            raise RuntimeError("C kernel dimension mismatch")

    def steps_per_run(self) -> int:
        return self.n_steps

    def bounds(self, y0s, threads=None):
        """Ultimate bounds of ``y0s (R, D)``."""
        if threads is not None:
            self.lib.fj_set_threads(int(threads))
        y0s = np.ascontiguousarray(y0s, dtype=np.float64)
        out = np.empty(len(y0s))

        def dp(a):
            return a.ctypes.data_as(ctypes.POINTER(ctypes.c_double))

        self.lib.fj_etdrk4(
            len(y0s),
            dp(y0s),
            dp(self.W_lin),
            dp(self.Q_T),
            dp(self.W_c),
            dp(self.W_new),
            dp(self.W_e),
            dp(self.H),
            dp(self.yp),
            self.m_half,
            dp(self.off),
            self.n_steps,
            self.j_tail,
            self.gamma,
            dp(out),
        )
        return out
