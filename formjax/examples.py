"""The numerical example of Section 5 as a preset, with its ambiguities as options.

The printed example is ambiguous in three places (``docs/theory.md``, Section 5): A's
second row is garbled ([0, 0] most likely, [1, 0] the alternative), the text says
gamma = 0.03 while Figs. 4-5 say g = 0.05, and the printed Q is Lemma 1's with reciprocal
entries. The phases of d_i are ``(i - 1) pi / 2``, which puts the followers on a rotating
ring around the leader.

:func:`reproduce_section5` runs the example once from a random initial state and
collects what the ``formjax paper`` command reports (:class:`Section5Run`).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import check_seed
from .dynamics import FormationSystem, Params, State, error_system_matrix
from .graph import Graph, Lemma1, lemma1
from .model import AgentModel, Formation
from .sampling import InitialConditions, sample_run
from .simulate import DEFAULT_MAX_STEPS, Trajectory, default_tolerances, simulate

__all__ = [
    "PAPER_ADJACENCY",
    "PAPER_C",
    "PAPER_K",
    "PAPER_OBSERVER_GAIN",
    "PaperExample",
    "Section5Run",
    "paper_example",
    "paper_formation",
    "paper_graph",
    "paper_model",
    "reproduce_section5",
    "ring_formation",
]

PAPER_ADJACENCY = np.array(
    [
        [0, 0, 0, 0, 0],
        [1, 0, 0, 1, 0],
        [0, 1, 0, 0, 0],
        [0, 0, 1, 0, 1],
        [1, 1, 0, 0, 0],
    ],
    dtype=float,
)
PAPER_K = np.array([[0.0333, -0.6113]])
PAPER_OBSERVER_GAIN = np.array([[0.0, 21.6926], [0.0, 1.6114]])
PAPER_C = 6.0

ARow2 = Literal["zero", "one"]


def paper_graph() -> Graph:
    """The graph of Fig. 1 (followers 1 and 4 hear the leader)."""
    return Graph(PAPER_ADJACENCY)


def paper_model(a_row2: ARow2 = "zero", gamma: float = 0.03) -> AgentModel:
    """A = [[-1, 1], [0, 0]] (or [[-1, 1], [1, 0]]), B = [0; 1], F = [1, 1],
    S = [[0, -0.1], [0.1, 0]], phi(x) = gamma [sin x1; sin x2]."""
    if a_row2 not in ("zero", "one"):
        raise ValueError(f"`a_row2` must be 'zero' ([0, 0]) or 'one' ([1, 0]), got {a_row2!r}")
    A = np.array([[-1.0, 1.0], [0.0 if a_row2 == "zero" else 1.0, 0.0]])
    return AgentModel(
        A=A,
        B=[[0.0], [1.0]],
        F=[[1.0, 1.0]],
        S=[[0.0, -0.1], [0.1, 0.0]],
        nonlinearity=jnp.sin,
        gamma=gamma,
    )


def ring_formation(t, params):
    """d_i(t) = r [sin(w t + th_i) - cos(w t + th_i); 2 sin(w t + th_i)] (Section 5, r = w = 1).

    ``params`` is a dict with ``phases (N,)``, ``radius`` and ``omega``.
    """
    ang = params["omega"] * t + params["phases"]
    return params["radius"] * jnp.stack([jnp.sin(ang) - jnp.cos(ang), 2.0 * jnp.sin(ang)], axis=-1)


def paper_formation(n_followers: int = 4) -> Formation:
    """The rotating ring of Section 5 with phases (i - 1) pi / 2."""
    params = {
        "phases": jnp.asarray(np.arange(n_followers) * np.pi / 2),
        "radius": jnp.asarray(1.0),
        "omega": jnp.asarray(1.0),
    }
    return Formation(ring_formation, params, n_followers=n_followers, n=2)


@dataclasses.dataclass(frozen=True)
class PaperExample:
    """The Section 5 scenario: system, published gains, Lemma 1 and sampling defaults.

    Attributes:
        system: the closed-loop network.
        params: the published c = 6, K, observer gain L and gamma.
        lemma: Lemma 1 with the chosen Q.
        initial: the initial-condition distribution (x_i(0) uniform in [-20, 20],
            leader at the origin, one random disturbance per follower).
        options: the ambiguity choices that were made.
    """

    system: FormationSystem
    params: Params
    lemma: Lemma1
    initial: InitialConditions
    options: dict


def paper_example(
    *, a_row2: ARow2 = "zero", gamma: float = 0.03, q_choice: str = "paper"
) -> PaperExample:
    """The paper's example with the ambiguities of the printed text as explicit options.

    Args:
        a_row2: ``"zero"`` for A = [[-1, 1], [0, 0]] (default), ``"one"`` for [[-1, 1], [1, 0]].
        gamma: Lipschitz constant of phi: 0.03 (text, default) or 0.05 (Figs. 4-5).
        q_choice: ``"paper"`` (Q = diag(1/q), the printed numbers) or ``"lemma"``.

    Example:
        >>> ex = paper_example()
        >>> round(float(ex.lemma.c_min), 2)
        5.55
    """
    graph = paper_graph()
    model = paper_model(a_row2, gamma)
    system = FormationSystem(model, graph, paper_formation(graph.n_followers))
    params = system.make_params(PAPER_C, PAPER_K, PAPER_OBSERVER_GAIN)
    return PaperExample(
        system=system,
        params=params,
        lemma=lemma1(graph.L1, q_choice),
        initial=InitialConditions(),
        options={"a_row2": a_row2, "gamma": float(gamma), "q_choice": q_choice},
    )


PAPER_CITATION = (
    "Wang, Zuo, Gong et al., Formation control with disturbance rejection for a class of "
    "Lipschitz nonlinear systems, Sci China Inf Sci 2017, 60(7):070202"
)


def _lemma_summary(lem: Lemma1) -> dict:
    return {
        "choice": lem.choice,
        "Q_construction": "diag(1/q)" if lem.choice == "paper" else "diag(q)",
        "Q_diag": [float(v) for v in lem.q],
        "p0": float(lem.p0),
        "q_min": float(lem.q_min),
        "q_max": float(lem.q_max),
        "c_bound": float(lem.c_min),
        "c_bound_formula": "c >= 2 q_max / p0",
    }


def _sorted_complex(z) -> dict:
    z = np.asarray(z, dtype=complex)
    z = z[np.lexsort((z.imag, z.real))]
    return {"real": [float(v) for v in z.real], "imag": [float(v) for v in z.imag]}


@dataclasses.dataclass(frozen=True)
class Section5Run:
    """One simulated run of the Section 5 example with the quantities the paper reports.

    Attributes:
        example: the scenario (system, Lemma 1 with the chosen Q, sampling defaults).
        params: the simulated gains (c, the published K and L).
        initial_state: the sampled initial :class:`~formjax.dynamics.State`.
        trajectory: the simulated :class:`~formjax.simulate.Trajectory`.
        tail: length (s) of the final window of the empirical ultimate bound.
        solver: the diffrax solver used, with ``rtol``, ``atol``, ``max_steps``, ``seed``.
        simulation_wall_s: wall time of the integration (s).
    """

    example: PaperExample
    params: Params
    initial_state: State
    trajectory: Trajectory
    tail: float
    solver: Any
    rtol: float
    atol: float
    max_steps: int
    seed: int
    simulation_wall_s: float

    @property
    def ok(self) -> bool:
        """True when the integration reached the horizon with a finite state."""
        return bool(self.trajectory.ok)

    @property
    def error_system_eigenvalues(self) -> np.ndarray:
        """Eigenvalues of the linear part of (14)/(16) for these gains."""
        return np.linalg.eigvals(error_system_matrix(self.example.system, self.params))

    def summary(self) -> dict:
        """Lemma 1 for both Q choices, eig(L1), the error-system spectrum and run metrics.

        Plain Python numbers, lists and dicts (ready for :func:`formjax._io.write_json`).
        """
        ex, traj, y0 = self.example, self.trajectory, self.initial_state
        lem = ex.lemma
        other = lemma1(ex.system.L1, "lemma" if lem.choice == "paper" else "paper")
        eig = self.error_system_eigenvalues
        slow = float(np.max(eig.real))
        e_norm = np.asarray(traj.error_norm)
        w_norm = np.asarray(traj.observer_error_norm)
        horizon = float(traj.ts[-1])
        c = float(self.params.c)
        return {
            "paper": PAPER_CITATION,
            "lemma1": _lemma_summary(lem),
            "lemma1_other_choice": _lemma_summary(other),
            "c": c,
            "c_satisfies_bound": {lem.choice: c >= lem.c_min, other.choice: c >= other.c_min},
            "gains": {
                "K": np.asarray(self.params.K).tolist(),
                "observer_gain_L": np.asarray(self.params.observer_gain).tolist(),
            },
            "A": np.asarray(ex.system.A).tolist(),
            "eig_L1": _sorted_complex(np.linalg.eigvals(np.asarray(ex.system.L1))),
            "error_system_eigenvalues": {
                **_sorted_complex(eig),
                "ordering": "(e_1..e_N, w_til_1..w_til_N), linear part of (14)/(16)",
                "min_real": float(np.min(eig.real)),
                "max_real": slow,
                "slowest_time_constant_s": -1.0 / slow if slow < 0 else None,
                "hurwitz": slow < 0,
            },
            "simulation": {
                "ok": self.ok,
                "status": traj.message,
                "horizon_s": horizon,
                "saved_points": int(traj.ts.shape[0]),
                "num_steps": int(traj.num_steps),
                "num_rejected_steps": int(traj.num_rejected_steps),
                "solver": {
                    "name": type(self.solver).__name__,
                    "stepsize_controller": "PIDController",
                    "rtol": self.rtol,
                    "atol": self.atol,
                    "max_steps": self.max_steps,
                },
                "seed": self.seed,
                "initial_state": {k: np.asarray(v).tolist() for k, v in y0._asdict().items()},
                "e_norm_initial": float(e_norm[0]),
                "e_norm_final": float(e_norm[-1]),
                "tail_window_s": [horizon - self.tail, horizon],
                "e_norm_tail_max": float(traj.tail_max(self.tail)),
                "w_til_norm_initial": float(w_norm[0]),
                "w_til_norm_final": float(w_norm[-1]),
                "simulation_wall_s": round(self.simulation_wall_s, 3),
            },
        }


def reproduce_section5(
    *,
    a_row2: ARow2 = "zero",
    gamma: float = 0.03,
    q_choice: str = "paper",
    c: float = PAPER_C,
    seed: int = 0,
    horizon: float = 80.0,
    tail: float = 20.0,
    save_dt: float = 0.01,
    solver=None,
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int = DEFAULT_MAX_STEPS,
    setup=None,
) -> Section5Run:
    """Simulate the Section 5 example once from a random initial state.

    The followers start uniformly in [-20, 20]^2, the leader at the origin, one random
    disturbance per follower and eta_i(0) = 0 (Fig. 6's w_hat(0) = L z(0)); the gains are
    the published K and L with coupling gain ``c``.

    Args:
        a_row2, gamma, q_choice: as in :func:`paper_example`.
        c: coupling gain of protocol (5).
        seed: PRNG seed of the initial state (run 0 of ``PRNGKey(seed)``).
        horizon: simulated time (s).
        tail: length of the final window of the empirical ultimate bound (s).
        save_dt: spacing of the saved time grid (s).
        solver: a diffrax solver (default Tsit5); rtol, atol, max_steps: its controller
            (rtol, atol default: :func:`formjax.simulate`'s, 1e-8 in float64).
        setup: another problem instead of the paper's example: any object with
            ``system``, ``params`` and ``initial`` (e.g. a :class:`formjax.Scenario`); its
            gains are simulated and ``a_row2``, ``gamma`` and ``c`` are not used.

    Returns:
        A :class:`Section5Run` (``.summary()`` gives the reported numbers).

    Raises:
        OutOfRangeError: if ``seed`` is not an integer in ``-2^63 .. 2^63 - 1``.
    """
    import diffrax  # imported on first use: a study needs none of it

    seed = check_seed(seed)
    default_rtol, default_atol = default_tolerances()
    rtol = default_rtol if rtol is None else rtol
    atol = default_atol if atol is None else atol
    if setup is None:
        ex = paper_example(a_row2=a_row2, gamma=gamma, q_choice=q_choice)
        params = ex.system.make_params(c, PAPER_K, PAPER_OBSERVER_GAIN)
    else:
        params = setup.params
        lem = lemma1(setup.system.L1, q_choice)
        ex = PaperExample(setup.system, params, lem, setup.initial, {"source": "scenario"})
    y0 = sample_run(jax.random.PRNGKey(seed), 0, ex.system, ex.initial)
    solver = diffrax.Tsit5() if solver is None else solver
    ts = jnp.linspace(0.0, horizon, round(horizon / save_dt) + 1)
    t0 = time.perf_counter()
    traj = simulate(
        ex.system,
        params,
        y0,
        horizon,
        saveat=ts,
        solver=solver,
        rtol=rtol,
        atol=atol,
        max_steps=max_steps,
    )
    jax.block_until_ready(traj.ys)
    return Section5Run(
        example=ex,
        params=params,
        initial_state=y0,
        trajectory=traj,
        tail=float(tail),
        solver=solver,
        rtol=float(rtol),
        atol=float(atol),
        max_steps=int(max_steps),
        seed=int(seed),
        simulation_wall_s=time.perf_counter() - t0,
    )
