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

__all__ = [
    "InitialConditions",
    "RandomDigraph",
    "exosystem_modes",
    "graph_key",
    "has_spanning_tree",
    "sample_run",
]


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
        graphs: a :class:`RandomDigraph`: every run gets its own graph, drawn from
            :func:`graph_key` ``(key, i)`` (a stream apart from the initial state's, so
            adding graphs leaves the initial states unchanged); None keeps the system's.
    """

    follower_box: float = 20.0
    leader_box: float = 0.0
    amplitude: tuple[float, float] = (0.5, 1.5)
    phase: tuple[float, float] = (0.0, 2 * np.pi)
    level: tuple[float, float] = (-1.0, 1.0)
    observer_box: float = 0.0
    graphs: RandomDigraph | None = None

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


#: stream of the per-run graphs, apart from the initial states' ``fold_in(key, i)``
GRAPH_STREAM = 0x6A7A


def graph_key(key, run_index):
    """The key of run ``run_index``'s graph: ``fold_in(fold_in(key, GRAPH_STREAM), i)``."""
    return jax.random.fold_in(jax.random.fold_in(key, GRAPH_STREAM), run_index)


def has_spanning_tree(adjacency):
    """Assumption 4 as a traced check: every follower is reachable from the leader (node 0).

    ``adjacency (N + 1, N + 1)``, row i lists whom i hears (information flows j -> i when
    ``adjacency[i, j] > 0``). Reachability by repeated squaring of the boolean closure
    ``(I + A) > 0``: ``ceil(log2(N + 1))`` products, no Python loop over nodes.
    """
    a = jnp.asarray(adjacency) > 0
    n = a.shape[-1]
    reach = (a | jnp.eye(n, dtype=bool)).astype(jnp.float32)
    for _ in range(max(1, int(np.ceil(np.log2(n))))):
        reach = (reach @ reach > 0).astype(jnp.float32)
    return jnp.all(reach[..., :, 0] > 0)


class RandomDigraph(eqx.Module):
    """Random leader-follower digraphs on N followers, one per run (the graph as data).

    Follower i hears each other node j (the leader included) independently with
    probability ``mean_in_degree / N`` (weights 1). Assumption 4 (a spanning tree rooted
    at the leader) is checked for every draw with :func:`has_spanning_tree`:
    ``on_failure="resample"`` draws again (up to ``max_tries``; a run still without a tree
    is flagged), ``"exclude"`` keeps the draw and flags the run. Flagged runs are counted
    in a study's summary and excluded from its statistics.

    Attributes:
        n_followers: N.
        mean_in_degree: expected number of nodes each follower hears (> 0, <= N).
        on_failure: ``"resample"`` or ``"exclude"``.
        max_tries: draws per run in resample mode.
    """

    n_followers: int = eqx.field(static=True)
    mean_in_degree: float = eqx.field(static=True, default=3.0)
    on_failure: str = eqx.field(static=True, default="resample")
    max_tries: int = eqx.field(static=True, default=64)

    def __check_init__(self):
        if not (isinstance(self.n_followers, int | np.integer) and self.n_followers >= 1):
            raise ValueError(f"`n_followers` must be an integer >= 1, got {self.n_followers!r}")
        if not 0 < self.mean_in_degree <= self.n_followers:
            raise ValueError(
                f"`mean_in_degree` must lie in (0, n_followers = {self.n_followers}], got "
                f"{self.mean_in_degree!r}"
            )
        if self.on_failure not in ("resample", "exclude"):
            raise ValueError(
                f"`on_failure` must be 'resample' or 'exclude', got {self.on_failure!r}"
            )
        if not (isinstance(self.max_tries, int) and self.max_tries >= 1):
            raise ValueError(f"`max_tries` must be an integer >= 1, got {self.max_tries!r}")

    def _draw(self, key):
        n = self.n_followers + 1
        p = self.mean_in_degree / self.n_followers
        a = (jax.random.uniform(key, (n, n)) < p).astype(jnp.result_type(float))
        a = a * (1.0 - jnp.eye(n, dtype=a.dtype))
        return a.at[0].set(0.0)

    def sample(self, key):
        """``(adjacency (N + 1, N + 1), ok)``: a draw and whether Assumption 4 holds."""
        if self.on_failure == "exclude":
            a = self._draw(key)
            return a, has_spanning_tree(a)

        def cond(c):
            i, _, ok = c
            return (~ok) & (i < self.max_tries)

        def body(c):
            i, _, _ = c
            a = self._draw(jax.random.fold_in(key, i))
            return i + 1, a, has_spanning_tree(a)

        a0 = self._draw(jax.random.fold_in(key, 0))
        _, a, ok = jax.lax.while_loop(cond, body, (jnp.int32(1), a0, has_spanning_tree(a0)))
        return a, ok


# --------------------------------------------------------------------------------------
# run ids and keys (64-bit)
# --------------------------------------------------------------------------------------


def _start(first: int) -> np.ndarray:
    """Run id ``first`` as the ``(hi, lo)`` uint32 pair the chunk program takes."""
    first = int(first)
    return np.array([first >> 32, first & 0xFFFFFFFF], dtype=np.uint32)


def _run_ids(start, chunk: int):
    """``(chunk, 2)`` uint32 pairs ``(hi, lo)`` of the run ids ``start .. start + chunk - 1``."""
    start = jnp.asarray(start, jnp.uint32)
    lo = start[1] + jnp.arange(chunk, dtype=jnp.uint32)  # wraps modulo 2^32 ...
    hi = start[0] + (lo < start[1]).astype(jnp.uint32)  # ... and carries
    return jnp.stack([hi, lo], axis=1)


def run_key(key, run_id):
    """PRNG key of one run from its ``(hi, lo)`` uint32 id pair.

    ``fold_in(key, lo)`` when ``hi == 0`` (every id below 2^32: the keys every earlier
    study used), ``fold_in(fold_in(key, lo), hi)`` above.
    """
    k_lo = jax.random.fold_in(key, run_id[1])
    return jnp.where(run_id[0] == 0, k_lo, jax.random.fold_in(k_lo, run_id[0]))
