"""The public namespace of formjax, imported on first use by ``formjax/__init__.py``.

``import formjax`` itself is cheap (no JAX): the package's ``__getattr__`` imports this
module the first time a public name is looked up, so ``formjax --help`` and the CLI's
argument errors answer before JAX, equinox, diffrax or cvxpy are imported. Add a public
name here.
"""

from ._errors import (
    AssumptionError,
    ControllabilityError,
    ExosystemAssumptionError,
    FormationFeasibilityError,
    InfeasibleLMIError,
    LipschitzWarning,
    NonFiniteError,
    NonlinearityError,
    ObservabilityError,
    OutOfRangeError,
    PrecisionError,
    PrecisionWarning,
    ProblemSizeError,
    ShapeError,
    SolverFailedError,
    SpanningTreeError,
    UnstableLoopWarning,
)

# fully distributed variant: adaptive coupling gains (Remark 4); the names are
# each module's __all__
from .adaptive import *  # noqa: F403
from .adaptive_engine import *  # noqa: F403

# Theorem 1 synthesis and certificates
from .certificates import (
    GainsCertificate,
    SteadyStateCertificate,
    gains_certificate,
    steady_state_certificate,
)
from .design import (
    Continuation,
    Design,
    SProcedureDesign,
    continuation_design,
    design,
    from_standard_gain,
    largest_sprocedure_gamma,
    lqr_gains,
    place_gains,
    sprocedure_design,
)
from .dynamics import (
    EdgeWeights,
    FormationSystem,
    Params,
    State,
    error_system_matrix,
    vector_field,
)

# batched Monte Carlo engine and studies
from .engine import (
    BatchEngine,
    EngineOptions,
    RawMetrics,
    StepChoice,
    StepSizeError,
    fast_sin,
    rk4_stability_limit,
)
from .examples import PaperExample, paper_example, paper_formation, paper_graph, paper_model
from .graph import Graph, Lemma1, lemma1, optimized_q, random_spanning_digraph
from .metrics import metrics_from_samples, observation_grid
from .model import (
    AgentModel,
    FeasibilityReport,
    Formation,
    check_formation_feasibility,
    estimate_lipschitz,
    formation_sup_norm,
    input_decomposition,
)
from .montecarlo import (
    ResourceError,
    StudyResult,
    SweepResult,
    estimate_resources,
    load_study,
    run_study,
    study_columns,
    summarize,
    sweep,
)
from .protocols import *  # noqa: F403
from .sampling import (
    InitialConditions,
    RandomDigraph,
    exosystem_modes,
    has_spanning_tree,
    sample_run,
)

# scenario files, named nonlinearities and formations
from .scenario import (
    GAIN_METHODS,
    Scenario,
    ScenarioError,
    load_scenario,
    paper_scenario_path,
    scenario_path,
    scenario_template,
)

# single-run simulation
from .simulate import *  # noqa: F403
from .stability import ModeStability, check_error_system, error_system_modes
from .statistics import Exceedance, bootstrap_quantiles, clopper_pearson, exceedance, sweep_scenario
from .synthesis import (
    Certificate,
    FeasibilityMap,
    GammaLimit,
    Theorem1Design,
    Theorem1Scalars,
    UltimateBound,
    best_design,
    check_certificate,
    feasibility_map,
    largest_certifiable_gamma,
    necessary_conditions,
    synthesize,
    theorem1_scalars,
    ultimate_bound,
)
from .synthesis_autodiff import differentiable_synthesis

# gradient-based tuning of (c, kappa, p1)
from .tuning import (
    CertifiedObjective,
    DesignPoint,
    EmpiricalObjective,
    GainScaleObjective,
    HeldOutResult,
    TuningResult,
    evaluate_designs,
    risk_statistic,
    tune,
    tune_gains,
    tune_sprocedure,
)

# uncertainty models sampled per run: link failures, noise, plant parameters
from .uncertainty import AccuracyWarning, Realisation, Uncertainty

# the public names: everything imported above except the submodules themselves
__all__ = sorted(
    k for k, v in dict(globals()).items() if not k.startswith("_") and type(v).__name__ != "module"
)
