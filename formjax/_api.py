"""The public namespace of formjax, imported on first use by ``formjax/__init__.py``.

``import formjax`` itself is cheap (no JAX): the package's ``__getattr__`` imports this
module the first time a public name is looked up, so ``formjax --help`` and the CLI's
argument errors answer before JAX, equinox, diffrax or cvxpy are imported.

The top level holds what a user of the README, ``docs/`` and the notebooks needs: the
entry points (simulate, study, design, tune), the problem types, options, results and
errors. Everything else stays in its submodule (``formjax.engine.BatchEngine``,
``formjax.adaptive.AdaptiveState``, ``formjax.tuning.tune_gains``, ...). Add a public name
here as ``from .module import name as name``.
"""

# errors and warnings
from ._errors import AssumptionError as AssumptionError
from ._errors import ControllabilityError as ControllabilityError
from ._errors import ExosystemAssumptionError as ExosystemAssumptionError
from ._errors import FormationFeasibilityError as FormationFeasibilityError
from ._errors import InfeasibleLMIError as InfeasibleLMIError
from ._errors import LipschitzWarning as LipschitzWarning
from ._errors import NonFiniteError as NonFiniteError
from ._errors import NonlinearityError as NonlinearityError
from ._errors import ObservabilityError as ObservabilityError
from ._errors import OutOfRangeError as OutOfRangeError
from ._errors import PrecisionError as PrecisionError
from ._errors import PrecisionWarning as PrecisionWarning
from ._errors import ProblemSizeError as ProblemSizeError
from ._errors import ShapeError as ShapeError
from ._errors import SolverFailedError as SolverFailedError
from ._errors import SpanningTreeError as SpanningTreeError
from ._errors import UnstableLoopWarning as UnstableLoopWarning

# the fully distributed variant: adaptive coupling gains (Remark 4)
from .adaptive import adaptive_params as adaptive_params
from .adaptive import simulate_adaptive as simulate_adaptive

# gain design, each with its proof
from .certificates import GainsCertificate as GainsCertificate
from .certificates import gains_certificate as gains_certificate
from .design import Design as Design
from .design import design as design
from .design import lqr_gains as lqr_gains

# the problem: closed loop, engine options, the paper's example, graphs, agent models
from .dynamics import FormationSystem as FormationSystem
from .dynamics import Params as Params
from .dynamics import State as State
from .dynamics import error_system_matrix as error_system_matrix
from .engine import EngineOptions as EngineOptions
from .engine import StepSizeError as StepSizeError
from .examples import paper_example as paper_example
from .examples import paper_formation as paper_formation
from .examples import paper_graph as paper_graph
from .examples import paper_model as paper_model
from .graph import Graph as Graph
from .graph import lemma1 as lemma1
from .graph import optimized_q as optimized_q
from .graph import random_spanning_digraph as random_spanning_digraph
from .model import AgentModel as AgentModel
from .model import Formation as Formation

# Monte Carlo studies and their runs
from .montecarlo import ResourceError as ResourceError
from .montecarlo import StudyResult as StudyResult
from .montecarlo import load_study as load_study
from .montecarlo import run_study as run_study
from .montecarlo import study_columns as study_columns
from .protocols import compare_protocols as compare_protocols
from .sampling import InitialConditions as InitialConditions
from .sampling import RandomDigraph as RandomDigraph
from .sampling import sample_run as sample_run

# scenario files
from .scenario import Scenario as Scenario
from .scenario import ScenarioError as ScenarioError
from .scenario import load_scenario as load_scenario
from .scenario import scenario_path as scenario_path
from .scenario_sweeps import sweep_scenario as sweep_scenario

# single-run simulation; statistics of studies; grid sweeps
from .simulate import Trajectory as Trajectory
from .simulate import simulate as simulate
from .statistics import exceedance as exceedance
from .sweeps import SweepResult as SweepResult
from .sweeps import sweep as sweep

# Theorem 1 synthesis
from .synthesis import Theorem1Design as Theorem1Design
from .synthesis import best_design as best_design
from .synthesis import feasibility_map as feasibility_map
from .synthesis import largest_certifiable_gamma as largest_certifiable_gamma
from .synthesis import synthesize as synthesize

# gradient-based tuning of (c, kappa, p1) and held-out evaluation
from .tuning import CertifiedObjective as CertifiedObjective
from .tuning import DesignPoint as DesignPoint
from .tuning import EmpiricalObjective as EmpiricalObjective
from .tuning import HeldOutResult as HeldOutResult
from .tuning import TuningResult as TuningResult
from .tuning import evaluate_designs as evaluate_designs
from .tuning import tune as tune

# uncertainty models sampled per run: link failures, noise, plant parameters
from .uncertainty import AccuracyWarning as AccuracyWarning
from .uncertainty import Uncertainty as Uncertainty

# the public names: everything imported above except the submodules themselves
__all__ = sorted(
    k for k, v in dict(globals()).items() if not k.startswith("_") and type(v).__name__ != "module"
)
