"""Random initial conditions and disturbances, one run per key.

Per-run randomness is derived as ``jax.random.fold_in(key, run_index)`` so a run's
sample does not depend on how runs are chunked or sharded. The disturbance of each
follower is drawn in the modal coordinates of S (Assumption 1): an amplitude and a
phase per oscillatory mode ``+-i omega`` and a level per zero eigenvalue.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .dynamics import FormationSystem, State

__all__ = ["InitialConditions", "exosystem_modes", "sample_run"]


def exosystem_modes(S) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Real modal basis of S: ``w(t) = sum_k a_k Re(v_k exp(i (omega_k t + ph_k)))``.

    Returns:
        ``(cos_basis, sin_basis, omegas)``: for oscillatory mode k, ``w(0)`` receives
        ``a_k (cos(ph_k) cos_basis[k] - sin(ph_k) sin_basis[k])``; zero modes have
        ``omega = 0``, ``sin_basis = 0`` and a signed level ``a_k``. Complex
        eigenvectors are scaled so a unit amplitude gives ``|w| = 1`` on average over
        a period; for a 2x2 rotation S, ``|w(t)| = a`` exactly.
    """
    S = np.asarray(S, dtype=np.float64)
    eig, vec = np.linalg.eig(S)
    cos_b, sin_b, om = [], [], []
    for lam, v in zip(eig, vec.T, strict=True):
        if abs(lam.imag) < 1e-12:
            vr = np.real(v)
            cos_b.append(vr / np.linalg.norm(vr))
            sin_b.append(np.zeros_like(vr))
            om.append(0.0)
        elif lam.imag > 0:
            v = v / np.linalg.norm(v) * np.sqrt(2.0)
            cos_b.append(np.real(v))
            sin_b.append(np.imag(v))
            om.append(float(lam.imag))
    return np.array(cos_b), np.array(sin_b), np.array(om)


class InitialConditions(eqx.Module):
    """Distribution of one run's initial state (defaults: the paper's Section 5).

    Attributes:
        follower_box: followers' x_i(0) uniform in ``[-b, b]^n`` (paper: 20).
        leader_box: leader x_0(0) uniform in ``[-b, b]^n``; 0 keeps it at the origin.
        amplitude: ``(lo, hi)`` range of each oscillatory mode's amplitude.
        phase: ``(lo, hi)`` range of each mode's phase (radians).
        level: ``(lo, hi)`` range of the level of each zero mode of S.
        observer_box: eta_i(0) uniform in ``[-b, b]^s``; 0 gives the paper's
            ``w_hat(0) = L z(0)`` (Fig. 6).
    """

    follower_box: float = 20.0
    leader_box: float = 0.0
    amplitude: tuple[float, float] = (0.5, 1.5)
    phase: tuple[float, float] = (0.0, 2 * np.pi)
    level: tuple[float, float] = (-1.0, 1.0)
    observer_box: float = 0.0

    def __check_init__(self):
        for name in ("follower_box", "leader_box", "observer_box"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"`{name}` must be a finite number >= 0, got {v}")
        for name in ("amplitude", "phase", "level"):
            lo, hi = getattr(self, name)
            if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
                raise ValueError(f"`{name}` must be a finite range (lo <= hi), got {(lo, hi)}")

    def sample(self, key, system: FormationSystem, S=None) -> State:
        """One run's initial :class:`State` from ``key``.

        Args:
            key: a JAX PRNG key (use ``fold_in(key, run_index)`` for run i).
            system: gives N, n, s and the exosystem S.
            S: exosystem whose modes parameterise w(0) (default: ``system.S``).
        """
        N, n, _, s = system.dims
        cos_b, sin_b, om = exosystem_modes(system.S if S is None else S)
        k_x, k_l, k_a, k_p, k_e = jax.random.split(key, 5)
        x = jax.random.uniform(k_x, (N, n), minval=-self.follower_box, maxval=self.follower_box)
        leader = jax.random.uniform(k_l, (n,), minval=-self.leader_box, maxval=self.leader_box)
        n_modes = len(om)
        is_osc = jnp.asarray(om > 0)
        amp = jax.random.uniform(
            k_a, (N, n_modes), minval=self.amplitude[0], maxval=self.amplitude[1]
        )
        lev = jax.random.uniform(k_a, (N, n_modes), minval=self.level[0], maxval=self.level[1])
        ph = jax.random.uniform(k_p, (N, n_modes), minval=self.phase[0], maxval=self.phase[1])
        a = jnp.where(is_osc, amp, lev)
        ph = jnp.where(is_osc, ph, 0.0)
        w = jnp.einsum("im,ms->is", a * jnp.cos(ph), jnp.asarray(cos_b)) - jnp.einsum(
            "im,ms->is", a * jnp.sin(ph), jnp.asarray(sin_b)
        )
        eta = jax.random.uniform(k_e, (N, s), minval=-self.observer_box, maxval=self.observer_box)
        return State(leader=leader, x=x, w=w, eta=eta)


def sample_run(
    key, run_index, system: FormationSystem, dist: InitialConditions | None = None
) -> State:
    """Initial state of run ``run_index``: ``dist.sample(fold_in(key, run_index), system)``."""
    dist = InitialConditions() if dist is None else dist
    return dist.sample(jax.random.fold_in(key, run_index), system)
