"""The numerical example of Section 5 as a preset, with its ambiguities as options.

See ``shared/paper/NOTES.md``: A's second row is garbled ([0, 0] most likely,
[1, 0] the alternative), the text says gamma = 0.03 while Figs. 4-5 say g = 0.05, and
the printed Q is Lemma 1's with reciprocal entries. The phases of d_i are
``(i - 1) pi / 2``, which puts the followers on a rotating ring around the leader.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax.numpy as jnp
import numpy as np

from .dynamics import FormationSystem, Params
from .graph import Graph, Lemma1, lemma1
from .model import AgentModel, Formation
from .sampling import InitialConditions

__all__ = [
    "PAPER_ADJACENCY",
    "PAPER_C",
    "PAPER_K",
    "PAPER_OBSERVER_GAIN",
    "PaperExample",
    "paper_example",
    "paper_formation",
    "paper_graph",
    "paper_model",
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
    """The paper's example with the ambiguities of NOTES.md as explicit options.

    Args:
        a_row2: ``"zero"`` for A = [[-1, 1], [0, 0]] (default), ``"one"`` for [[-1, 1], [1, 0]].
        gamma: Lipschitz constant of phi: 0.03 (text, default) or 0.05 (Figs. 4-5).
        q_choice: ``"paper"`` (Q = diag(1/q), the printed numbers) or ``"lemma"``.

    Example:
        >>> ex = paper_example()
        >>> round(ex.lemma.c_min, 2)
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
