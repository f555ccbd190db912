"""Plain diffrax, as a user would write it: ``jax.vmap`` of ``diffeqsolve`` over runs.

The vector field is formjax's own :func:`formjax.dynamics.vector_field` (what a formjax user
holding diffrax would reach for), Tsit5 with either a constant step or a PID controller,
``SaveAt(ts=grid, fn=...)`` so only ||e|| on the observation grid is kept, jitted once
and applied chunk by chunk.
"""

from __future__ import annotations

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

import formjax
from formjax.dynamics import vector_field

__all__ = ["DiffraxPlain"]


class DiffraxPlain:
    """``bounds(y0s)`` for the problem with Tsit5 and ``controller`` ("constant" or "pid")."""

    def __init__(self, p, controller="constant", dt=0.02, rtol=1e-6, atol=1e-9, chunk=2000):
        self.p, self.chunk = p, chunk
        system, params = p.system, p.params
        grid = jnp.asarray(p.obs_grid())
        if controller == "constant":
            ctrl, dt0, max_steps = diffrax.ConstantStepSize(), dt, round(p.horizon / dt) + 1
        elif controller == "pid":
            ctrl, dt0, max_steps = diffrax.PIDController(rtol=rtol, atol=atol), 1e-3, 100_000
        else:
            raise ValueError(f"`controller` must be 'constant' or 'pid', got {controller!r}")
        term = diffrax.ODETerm(vector_field)

        def err_norm(t, y, args):
            return jnp.linalg.norm(system.formation_error(t, y, args[1]))

        def one(y0):
            sol = diffrax.diffeqsolve(
                term,
                diffrax.Tsit5(),
                0.0,
                p.horizon,
                dt0,
                y0,
                args=(system, params),
                saveat=diffrax.SaveAt(ts=grid, fn=err_norm),
                stepsize_controller=ctrl,
                max_steps=max_steps,
            )
            return jnp.max(sol.ys), sol.stats["num_steps"]

        self._run = jax.jit(jax.vmap(one))

    def _state(self, Y):
        p = self.p
        lead, x, w, eta = p.split(Y)
        return formjax.State(
            leader=jnp.asarray(lead), x=jnp.asarray(x), w=jnp.asarray(w), eta=jnp.asarray(eta)
        )

    def bounds(self, y0s):
        """Ultimate bounds of ``y0s (R, dim)``; also sets ``self.last_steps`` (mean steps)."""
        outs, steps = [], []
        for lo in range(0, len(y0s), self.chunk):
            b, ns = self._run(self._state(y0s[lo : lo + self.chunk]))
            outs.append(np.asarray(b))
            steps.append(np.asarray(ns))
        self.last_steps = float(np.concatenate(steps).mean())
        return np.concatenate(outs)
