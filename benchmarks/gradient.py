"""Gradient cost: d/d(c, gamma) of a Monte Carlo loss, forward and reverse mode, relative to
the forward pass.

Loss: the mean over a batch of runs of the engine's smooth surrogate of the ultimate bound
(``EngineOptions.soft_temperature``: log-mean-exp of ||e|| over the tail window), the
differentiable path the tuning code uses. Parameters: the coupling gain c and gamma (kappa of
Theorem 1 is not a simulation parameter: it only enters the certificate, so the
simulation's gradient is with respect to c and gamma). Reverse mode with
``checkpoint=True`` (envelope blocks recomputed), forward mode with ``jax.jacfwd``. ETDRK4 at
dt = 0.25 s with the Hermite output between step ends, as in ``ratio.py`` and the single run
of ``scaling.py``.
"""

from __future__ import annotations

import time

import numpy as np

__all__ = ["gradient_report"]


def _timed(fn, *args, repeat=2):
    t = time.perf_counter()
    out = fn(*args)
    _block(out)
    first = time.perf_counter() - t
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        _block(fn(*args))
        best = min(best, time.perf_counter() - t)
    return first - best, best, out


def _block(x):
    import jax

    jax.tree_util.tree_map(lambda a: a.block_until_ready(), x)


def gradient_report(p, quick=False):
    import jax
    import jax.numpy as jnp

    from benchmarks.formjax_entry import exp_options
    from formjax.engine import BatchEngine

    runs = 64 if quick else 256
    opts = exp_options(p, soft_temperature=0.05, checkpoint=True).resolve(
        p.system, p.params, check=False
    )
    eng = BatchEngine(p.system, opts)
    Y0 = jnp.asarray(p.initial_states(runs).T)

    def loss(c, gamma):
        prm = p.params._replace(c=c, gamma=gamma)
        return jnp.mean(eng.run(prm, Y0).soft_bound)

    c0, g0 = jnp.asarray(float(p.params.c)), jnp.asarray(float(p.params.gamma))
    fwd = jax.jit(loss)
    rev = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
    fmode = jax.jit(jax.jacfwd(loss, argnums=(0, 1)))
    out = dict(
        runs=runs, dt=opts.dt, horizon=p.horizon, soft_temperature=0.05, params=["c", "gamma"]
    )
    cf, tf, val = _timed(fwd, c0, g0)
    out["forward"] = dict(seconds=tf, compile_s=cf, loss=float(val))
    cr, tr, (_v2, g_rev) = _timed(rev, c0, g0)
    out["reverse"] = dict(
        seconds=tr, compile_s=cr, ratio_to_forward=tr / tf, grad=[float(g) for g in g_rev]
    )
    cm, tm, g_fwd = _timed(fmode, c0, g0)
    out["forward_mode"] = dict(
        seconds=tm, compile_s=cm, ratio_to_forward=tm / tf, grad=[float(g) for g in g_fwd]
    )
    # forward mode one direction at a time: gamma does not enter the matrix functions, so
    # its jvp skips their tangents (jacfwd's batched tangents carry c's and gamma's together)

    def per_direction(c, gamma):
        _, dc = jax.jvp(lambda x: loss(x, gamma), (c,), (jnp.ones_like(c),))
        _, dg = jax.jvp(lambda x: loss(c, x), (gamma,), (jnp.ones_like(gamma),))
        return dc, dg

    cs, ts, g_sep = _timed(jax.jit(per_direction), c0, g0)
    out["forward_mode_per_direction"] = dict(
        seconds=ts, compile_s=cs, ratio_to_forward=ts / tf, grad=[float(g) for g in g_sep]
    )
    ref = np.array(out["forward_mode"]["grad"])
    out["modes_agree_rel"] = float(
        max(
            np.max(np.abs(np.array(out[m]["grad"]) / ref - 1))
            for m in ("reverse", "forward_mode_per_direction")
        )
    )
    print(
        f"gradient: forward {tf:.2f} s, reverse {tr:.2f} s (x{tr / tf:.2f}), forward mode "
        f"{tm:.2f} s (x{tm / tf:.2f}), one jvp per parameter {ts:.2f} s (x{ts / tf:.2f}), "
        f"{runs} runs",
        flush=True,
    )
    return out
