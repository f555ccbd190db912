"""formjax: differentiable, batched simulation of leader-follower formation control
with disturbance observers for Lipschitz nonlinear multi-agent systems
(Wang, Zuo, Gong et al., Sci China Inf Sci 2017, 60(7):070202).

The library never changes JAX's global configuration; enable float64 yourself with
``jax.config.update("jax_enable_x64", True)`` (the CLI, tests and benchmarks do).
"""

from ._errors import (
    AssumptionError,
    ControllabilityError,
    ExosystemAssumptionError,
    FormationFeasibilityError,
    InfeasibleLMIError,
    LipschitzWarning,
    NonlinearityError,
    ObservabilityError,
    ShapeError,
    SpanningTreeError,
)
from .dynamics import FormationSystem, Params, State, error_system_matrix, vector_field
from .examples import PaperExample, paper_example, paper_formation, paper_graph, paper_model
from .graph import Graph, Lemma1, lemma1, random_spanning_digraph
from .model import (
    AgentModel,
    FeasibilityReport,
    Formation,
    check_formation_feasibility,
    estimate_lipschitz,
    input_decomposition,
)
from .sampling import InitialConditions, exosystem_modes, sample_run

__version__ = "0.1.0"

# Theorem 1 synthesis and certificates (issue 3)
from .certificates import GainsCertificate, gains_certificate, optimized_q

# batched Monte Carlo engine and studies (issue 4)
from .engine import BatchEngine, EngineOptions, RawMetrics, fast_sin, rk4_stability_limit
from .metrics import metrics_from_samples, observation_grid
from .montecarlo import StudyResult, SweepResult, load_study, run_study, summarize, sweep

# single-run simulation (issue 2)
from .simulate import (
    STATUS_MAX_STEPS,
    STATUS_NONFINITE,
    STATUS_OK,
    STATUS_SOLVER_FAILED,
    Trajectory,
    default_solver,
    simulate,
)
from .synthesis import (
    Certificate,
    FeasibilityMap,
    GammaLimit,
    Theorem1Design,
    Theorem1Scalars,
    UltimateBound,
    best_design,
    check_certificate,
    differentiable_synthesis,
    feasibility_map,
    formation_sup_norm,
    largest_certifiable_gamma,
    necessary_conditions,
    synthesize,
    theorem1_scalars,
    ultimate_bound,
)

# gradient-based tuning of (c, kappa, p1) (issue 5)
from .tuning import (
    CertifiedObjective,
    DesignPoint,
    EmpiricalObjective,
    HeldOutResult,
    TuningResult,
    evaluate_designs,
    tune,
)

# isort: split
# fully distributed variant: adaptive coupling gains (issue 14, Remark 4)
from .adaptive import (
    AdaptiveParams,
    AdaptiveState,
    ProtocolComparison,
    adaptive_params,
    adaptive_state,
    adaptive_vector_field,
    compare_protocols,
    gain_bound,
    simulate_adaptive,
)
