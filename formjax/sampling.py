"""Random initial conditions and disturbances, one run per key.

Per-run randomness is derived as ``jax.random.fold_in(key, run_index)`` so a run's
sample does not depend on how runs are chunked or sharded. The disturbance of each
follower is drawn in the modal coordinates of S (Assumption 1): an amplitude and a
phase per oscillatory mode ``+-i omega`` and a level per zero eigenvalue.
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .dynamics import FormationSystem, State

__all__ = [
    "GRAPH_MODELS",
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


def sample_graph(graphs, key, run_id):
    """Run ``run_id``'s ``(adjacency, ok)`` from the study ``key`` (``run_id`` a ``(hi, lo)``
    pair, :func:`run_key`): ``graphs.sample_run(key, run_id)`` when the family defines it
    (a family that draws from other streams of the study key too), otherwise
    ``graphs.sample`` with the graph stream's key of the run."""
    if hasattr(graphs, "sample_run"):
        return graphs.sample_run(key, run_id)
    return graphs.sample(run_key(jax.random.fold_in(key, GRAPH_STREAM), run_id))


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


#: the largest ``max_tries`` of :class:`RandomDigraph`: redraws of one run's graph inside the
#: compiled program (a batch waits for its slowest run)
MAX_GRAPH_TRIES = 1024
#: draws of the up-front estimate of a family's spanning-tree probability
ESTIMATE_DRAWS = 256


@functools.lru_cache(maxsize=64)
def _tree_probability(family: tuple, draws: int, seed: int) -> float:
    rng = np.random.default_rng(seed)
    return float(np.mean([_np_has_tree(family, rng) for _ in range(draws)]))


def _np_has_tree(family: tuple, rng) -> bool:
    """One draw of a family in NumPy (sparse) and whether the leader reaches every node."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order

    model, N, mean_in_degree, radius, k, box = family
    n = N + 1
    if model == "erdos_renyi":
        p = mean_in_degree / N
        if n * n <= 1 << 16:
            hear = rng.random((n, n)) < p
            np.fill_diagonal(hear, False)
            hear[0] = False
            rows, cols = np.nonzero(hear)
        else:  # edge count, then endpoints (a duplicate is rare at large N)
            m = rng.binomial(N * N, p)
            rows = rng.integers(1, n, m)
            cols = rng.integers(0, N, m)
            cols = cols + (cols >= rows)  # never itself
    else:
        from scipy.spatial import cKDTree

        pos = rng.random((n, len(box))) * np.asarray(box)
        tree = cKDTree(pos)
        if model == "geometric":
            pairs = tree.query_pairs(radius, output_type="ndarray")
            rows = np.concatenate([pairs[:, 0], pairs[:, 1]])
            cols = np.concatenate([pairs[:, 1], pairs[:, 0]])
        else:
            _, nb = tree.query(pos[1:], k + 1)
            rows = np.repeat(np.arange(1, n), k)
            cols = nb[:, 1:].reshape(-1)
        keep = rows != 0
        rows, cols = rows[keep], cols[keep]
    # information flows j -> i when i hears j: edge (cols, rows)
    flow = coo_matrix((np.ones(rows.size), (cols, rows)), shape=(n, n)).tocsr()
    return breadth_first_order(flow, 0, directed=True, return_predecessors=False).size == n


#: the per-run digraph families of :class:`RandomDigraph`
GRAPH_MODELS = ("erdos_renyi", "geometric", "knn")

# the parameter each family takes; giving another family's is an error
_MODEL_PARAMETER = {"erdos_renyi": "mean_in_degree", "geometric": "radius", "knn": "k"}


def _is_real(v) -> bool:
    return isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool)


def _is_integer(v) -> bool:
    return isinstance(v, int | np.integer) and not isinstance(v, bool)


class RandomDigraph(eqx.Module):
    """Random leader-follower digraphs on N followers, one per run (the graph as data).

    Node 0 is the leader and hears nobody (row 0 is zero); row i lists whom follower i
    hears; every edge has weight 1. Three families (``model``):

    * ``"erdos_renyi"`` (default): follower i hears each other node j (the leader
      included) independently with probability ``mean_in_degree / N``;
    * ``"geometric"``: the N + 1 nodes get positions uniform in the box
      ``[0, box[0]] x [0, box[1]] x ...`` (:meth:`positions`, the leader's first) and
      follower i hears every other node j with ``||p_i - p_j|| <= radius``;
    * ``"knn"``: the same positions; follower i hears its ``k`` nearest other nodes (at
      equal distances the lower index first), so every in-degree is exactly k.

    Assumption 4 (a spanning tree rooted at the leader) is checked for every draw with
    :func:`has_spanning_tree`: ``on_failure="resample"`` draws again (draw t from
    ``fold_in(key, t)``, up to ``max_tries``; a run still without a tree is flagged),
    ``"exclude"`` keeps the draw from ``key`` itself and flags the run. Flagged runs are
    counted in a study's summary and excluded from its statistics. Everything is traced:
    fixed shapes, no Python loop over nodes, one compile for every run.

    Attributes:
        n_followers: N.
        mean_in_degree: Erdős–Rényi only: the expected number of nodes each follower
            hears, in (0, N] (default 3).
        on_failure: ``"resample"`` or ``"exclude"``.
        max_tries: draws per run in resample mode.
        model: ``"erdos_renyi"``, ``"geometric"`` or ``"knn"``.
        radius: geometric only (required): the hearing radius, in (0, the box's diagonal]
            (``sqrt(2)`` for the unit square).
        k: knn only (required): the number of nodes each follower hears, ``1 <= k <= N``.
        box: geometric and knn: side lengths of the box of the positions (unit square).

    Raises:
        ValueError: one line naming the bad argument.

    Example:
        >>> g = RandomDigraph(6, model="knn", k=2, on_failure="exclude")
        >>> a, ok = g.sample(jax.random.PRNGKey(0))
        >>> a.shape, [int(d) for d in a.sum(axis=1)]
        ((7, 7), [0, 2, 2, 2, 2, 2, 2])
    """

    n_followers: int = eqx.field(static=True)
    mean_in_degree: float | None = eqx.field(static=True, default=None)
    on_failure: str = eqx.field(static=True, default="resample")
    max_tries: int = eqx.field(static=True, default=64)
    model: str = eqx.field(static=True, default="erdos_renyi")
    radius: float | None = eqx.field(static=True, default=None)
    k: int | None = eqx.field(static=True, default=None)
    box: tuple[float, ...] = eqx.field(static=True, default=(1.0, 1.0))

    def __post_init__(self):
        N = self.n_followers
        if not (_is_integer(N) and N >= 1):
            raise ValueError(f"`n_followers` must be an integer >= 1, got {N!r}")
        from ._size import MAX_FOLLOWERS, check_size

        check_size("`n_followers` of a random topology", "N", N, MAX_FOLLOWERS)
        if self.model not in GRAPH_MODELS:
            raise ValueError(f"`model` must be one of {GRAPH_MODELS}, got {self.model!r}")
        for model, name in _MODEL_PARAMETER.items():
            if model != self.model and getattr(self, name) is not None:
                raise ValueError(
                    f"`{name}` applies to model={model!r} only, got {name}="
                    f"{getattr(self, name)!r} with model={self.model!r}"
                )
        box = self.box
        if not (
            isinstance(box, tuple | list)
            and len(box) >= 1
            and all(_is_real(b) and np.isfinite(b) and b > 0 for b in box)
        ):
            raise ValueError(f"`box` must be a non-empty tuple of side lengths > 0, got {box!r}")
        object.__setattr__(self, "box", tuple(float(b) for b in box))
        if self.model == "erdos_renyi":
            deg = 3.0 if self.mean_in_degree is None else self.mean_in_degree
            if not (_is_real(deg) and 0 < deg <= N):
                raise ValueError(
                    f"`mean_in_degree` must lie in (0, n_followers = {N}], got {deg!r}"
                )
            object.__setattr__(self, "mean_in_degree", float(deg))
        elif self.model == "geometric":
            diagonal = math.hypot(*self.box)
            r = self.radius
            if r is None:
                raise ValueError("`radius` is required with model='geometric' (e.g. 0.4)")
            if not (_is_real(r) and 0 < r <= diagonal):
                raise ValueError(
                    f"`radius` must lie in (0, {diagonal:.6g}] (the diagonal of box "
                    f"{self.box}), got {r!r}"
                )
            object.__setattr__(self, "radius", float(r))
        else:
            if self.k is None:
                raise ValueError("`k` is required with model='knn' (e.g. 3)")
            if not (_is_integer(self.k) and 1 <= self.k <= N):
                raise ValueError(
                    f"`k` must be an integer with 1 <= k <= n_followers = {N}, got {self.k!r}"
                )
            object.__setattr__(self, "k", int(self.k))
        if self.on_failure not in ("resample", "exclude"):
            raise ValueError(
                f"`on_failure` must be 'resample' or 'exclude', got {self.on_failure!r}"
            )
        if not (_is_integer(self.max_tries) and 1 <= self.max_tries <= MAX_GRAPH_TRIES):
            raise ValueError(
                f"`max_tries` must be an integer in 1 .. {MAX_GRAPH_TRIES} (redraws per run "
                f"inside the compiled program), got {self.max_tries!r}"
            )
        object.__setattr__(self, "max_tries", int(self.max_tries))

    def describe(self) -> str:
        """The family in one phrase, e.g. ``erdos_renyi (N = 8, mean_in_degree = 0.1)``."""
        name = _MODEL_PARAMETER[self.model]
        return f"{self.model} (N = {self.n_followers}, {name} = {getattr(self, name):g})"

    def spanning_tree_probability(self, draws: int = ESTIMATE_DRAWS, seed: int = 0) -> float:
        """Fraction of ``draws`` independent draws of this family (in NumPy and SciPy, sparse:
        nothing compiled, cost about linear in the edges) that satisfy Assumption 4."""
        fam = (self.model, self.n_followers, self.mean_in_degree, self.radius, self.k, self.box)
        return _tree_probability(fam, int(draws), int(seed))

    def check_feasible(self, draws: int = ESTIMATE_DRAWS) -> float:
        """The estimated per-draw probability of a spanning tree (:meth:`spanning_tree_
        probability`), checked before anything is compiled.

        Raises:
            SpanningTreeError: no draw of ``draws`` has a spanning tree rooted at the leader:
                every run would use up its ``max_tries`` redraws (or, with ``"exclude"``, be
                excluded) and the study would have no valid run.
        """
        from ._errors import SpanningTreeError

        p = self.spanning_tree_probability(draws)
        tries = self.max_tries if self.on_failure == "resample" else 1
        if p == 0.0:
            raise SpanningTreeError(
                f"random topology {self.describe()}: none of {draws} draws has a spanning tree "
                f"rooted at the leader (Assumption 4; estimated probability < {3 / draws:.2g} "
                f"per draw), so with on_failure = {self.on_failure!r} and {tries} draw(s) per "
                f"run nearly every run would be flagged; make the graphs denser (raise "
                f"`{_MODEL_PARAMETER[self.model]}`)"
            )
        flagged = (1.0 - p) ** tries
        if flagged > 0.5:
            import warnings

            warnings.warn(
                f"random topology {self.describe()}: estimated probability of a spanning tree "
                f"{p:.3g} per draw, so about {flagged:.0%} of the runs will have none after "
                f"{tries} draw(s) and be flagged (excluded from the statistics)",
                stacklevel=2,
            )
        return p

    def positions(self, key):
        """Node positions ``(N + 1, len(box))``, leader first: ``uniform(key) * box``."""
        p = jax.random.uniform(key, (self.n_followers + 1, len(self.box)))
        return p * jnp.asarray(self.box, p.dtype)[None, :]

    def adjacency_from_positions(self, positions):
        """The geometric or knn adjacency ``(N + 1, N + 1)`` of given node positions.

        Row 0 (the leader) is zero and the diagonal is zero. Exact distance ties in the
        knn family go to the lower node index.
        """
        if self.model == "erdos_renyi":
            raise ValueError("`model` 'erdos_renyi' has no positions; use geometric or knn")
        p = jnp.asarray(positions)
        n = self.n_followers + 1
        diff = p[:, None, :] - p[None, :, :]
        dist = jnp.sqrt(jnp.sum(diff * diff, axis=-1))
        self_loop = jnp.eye(n, dtype=bool)
        f = jnp.result_type(float)
        if self.model == "geometric":
            a = ((dist <= self.radius) & ~self_loop).astype(f)
        else:  # the k first of a stable sort, itself last (k <= N others exist)
            order = jnp.argsort(jnp.where(self_loop, jnp.inf, dist), axis=1, stable=True)
            rows = jnp.arange(n)[:, None]
            a = jnp.zeros((n, n), f).at[rows, order[:, : self.k]].set(1.0)
        return a.at[0].set(0.0)

    def _draw(self, key):
        if self.model != "erdos_renyi":
            return self.adjacency_from_positions(self.positions(key))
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
