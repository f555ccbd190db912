"""The generic forcing path: a formation that is not a finite sum of harmonics.

The paper's example (Fig. 1's graph, the published gains) with the ring replaced by a
reconfiguring ring: the radius ramps from ``r0`` to ``r1`` with a tanh profile centred at
``t_c`` (width ``tau``), so the forcing is a tanh times harmonics, not a finite sum of
harmonics, and it changes inside the metric's tail window. With ``A = [[-1, 1], [0, 0]]``
and ``B = [0; 1]`` condition (26) of Remark 3 reads ``d_2 = d_1 + d_1'``, so::

    d_1i = rho(t) (sin a_i - cos a_i),  a_i = omega t + th_i,
    d_2i = d_1i + d_1i',  rho(t) = r0 + (r1 - r0) (1 + tanh((t - t_c) / tau)) / 2.

formjax gets it through the public API (``Formation(fn, params)``, its rate by autodiff);
the C RK4 kernel and the DOP853 reference get it as a closed form in NumPy written here
(derivatives by hand), tabulated by the C kernel's wrapper on its half-step grid.

Entries, on the same runs, one thread / one XLA device each, timed in turn ``reps`` times
(like ``benchmarks/ratio.py``): formjax's exponential kernel (dt 0.25 s, no start-up
phase, Hermite output: ``ratio.py``'s configuration) and the C RK4 kernel at 0.025 s, each
on this formation and on the ring (the per-run cost should not depend on the forcing:
formjax tabulates whatever forcing the formation gives once per study). Every entry is
checked against DOP853 (rtol = atol = 1e-11) on the first ``check`` runs: gate 1e-4.

Run: ``PYTHONPATH=. python benchmarks/generic_forcing.py [--runs 2048] [--reps 3]``; also
the ``generic`` section of ``benchmarks/run_all.py``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

RAMP = dict(r0=1.0, r1=2.0, omega=1.0, t_c=45.0, tau=2.0)


def ramp_formation_jax(t, params):
    """formjax's form: ``(N, 2)``; d_2 = d_1 + d_1' with d_1' by forward-mode autodiff."""
    import jax
    import jax.numpy as jnp

    def d1(tt):
        rho = params["r0"] + (params["r1"] - params["r0"]) * 0.5 * (
            1.0 + jnp.tanh((tt - params["t_c"]) / params["tau"])
        )
        a = params["omega"] * tt + params["phases"]
        return rho * (jnp.sin(a) - jnp.cos(a))

    v, dv = jax.jvp(d1, (t,), (jnp.ones_like(t),))
    return jnp.stack([v, v + dv], axis=-1)


def ramp_formation_numpy(phases, r0, r1, omega, t_c, tau):
    """The same formation in closed form: ``t (..., 1) -> (d, d')``, each ``(..., N, 2)``."""
    phases = np.asarray(phases, dtype=np.float64)

    def fn(t):
        t = np.asarray(t, dtype=np.float64)
        th = np.tanh((t - t_c) / tau)
        sig = 0.5 * (1.0 + th)
        sig1 = 0.5 * (1.0 - th * th) / tau
        sig2 = -th * (1.0 - th * th) / tau**2
        rho, rho1, rho2 = r0 + (r1 - r0) * sig, (r1 - r0) * sig1, (r1 - r0) * sig2
        a = omega * t + phases
        f = np.sin(a) - np.cos(a)
        f1 = omega * (np.cos(a) + np.sin(a))
        f2 = -(omega**2) * f
        d1 = rho * f
        d1p = rho1 * f + rho * f1
        d1pp = rho2 * f + 2.0 * rho1 * f1 + rho * f2
        return np.stack([d1, d1 + d1p], axis=-1), np.stack([d1p, d1p + d1pp], axis=-1)

    return fn


def ramp_problem(horizon=60.0, tail=20.0, **ramp):
    """The benchmark :class:`~benchmarks.problem.Problem` of the paper's example with the
    reconfiguring ring (``ramp`` overrides :data:`RAMP`)."""
    import jax.numpy as jnp

    import formjax
    from benchmarks.problem import problem_from

    cfg = {**RAMP, **ramp}
    ex = formjax.paper_example()
    N = ex.system.n_followers
    phases = np.arange(N) * np.pi / 2
    fparams = {"phases": jnp.asarray(phases), **{k: jnp.asarray(v) for k, v in cfg.items()}}
    form = formjax.Formation(ramp_formation_jax, fparams, n_followers=N, n=2)
    system = formjax.FormationSystem(ex.system.model, ex.system.graph, form)
    params = ex.params._replace(formation=fparams)
    return problem_from(
        system, params, horizon, tail, formation_fn=ramp_formation_numpy(phases, **cfg)
    )


def generic_report(runs=2048, reps=3, check=8, dt=0.25, rk4_dt=0.025, ring_ref=None, log=print):
    """Interleaved timings and the accuracy gate (see the module docstring); a dict.
    ``ring_ref``: DOP853 bounds of the ring on the first ``check`` runs, if known."""
    import os

    import jax

    jax.config.update("jax_enable_x64", True)
    from benchmarks.baselines.c_kernel import CKernel, available
    from benchmarks.baselines.reference import reference_bounds
    from benchmarks.formjax_entry import FormjaxEntry
    from benchmarks.problem import make_problem
    from benchmarks.ratio import interleaved_rates

    why = available()
    if why is not None:
        return {"skipped": why}
    probs = {"ramp": ramp_problem(), "ring": make_problem()}
    y0s = probs["ring"].initial_states(runs)  # the same runs for every entry
    out = dict(runs=runs, reps=reps, check_runs=check, dt=dt, rk4_dt=rk4_dt, ramp=RAMP)
    out["load_start"] = os.getloadavg()
    entries, compile_s = {}, {}
    for name, p in probs.items():
        fj = FormjaxEntry(
            p, dt=dt, chunk=runs, integrator="exp", warmup=0.0, dense_output="hermite"
        )
        t = time.perf_counter()
        fj.compile()
        compile_s[name] = time.perf_counter() - t
        ck = CKernel(p)
        tab = ck.tables(rk4_dt, round(p.horizon / rk4_dt))
        entries[f"formjax exp {name}"] = lambda fj=fj: fj.bounds(y0s)
        entries[f"C RK4 {name}"] = lambda ck=ck, tab=tab: ck.bounds(y0s, rk4_dt, tab, threads=1)
    out["formjax_compile_s"] = compile_s
    t = time.perf_counter()
    refs = {"ramp": reference_bounds(probs["ramp"], y0s[:check])}
    if ring_ref is None:
        ring_ref = reference_bounds(probs["ring"], y0s[:check])
    refs["ring"] = np.asarray(ring_ref)[:check]
    out["reference_s"] = time.perf_counter() - t
    err = {}
    for k, f in entries.items():  # warm-up call, and the accuracy gate
        ub = np.asarray(f())
        ref = refs[k.split()[-1]]
        err[k] = float(np.max(np.abs(ub[:check] / ref - 1)))
        if not np.all(np.isfinite(ub)):
            err[k] = float("inf")
    out["max_rel_err_vs_dop853"] = err
    out["ramp_vs_ring_bound_change"] = float(np.max(np.abs(refs["ramp"] / refs["ring"] - 1)))
    wall, cpu = interleaved_rates(entries, runs, reps)
    out["runs_per_s_wall"], out["runs_per_cpu_s"] = wall, cpu
    for label, tab in (("wall", wall), ("cpu", cpu)):
        for name in probs:
            r = np.asarray(tab[f"formjax exp {name}"]) / np.asarray(tab[f"C RK4 {name}"])
            out[f"formjax_over_c_rk4_{name}_{label}"] = float(np.median(r))
        r = np.asarray(tab["formjax exp ramp"]) / np.asarray(tab["formjax exp ring"])
        out[f"formjax_ramp_over_ring_{label}"] = float(np.median(r))
    out["accurate"] = all(e <= 1e-4 for e in err.values())
    out["load_end"] = os.getloadavg()
    for k in entries:
        log(
            f"{k:18s} err {err[k]:.1e}  runs/s wall "
            + " ".join(f"{x:7.0f}" for x in wall[k])
            + "  per CPU-s "
            + " ".join(f"{x:7.0f}" for x in cpu[k])
        )
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=2048)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--check", type=int, default=8, help="runs checked against DOP853")
    a = ap.parse_args(argv)
    res = generic_report(a.runs, a.reps, a.check)
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
