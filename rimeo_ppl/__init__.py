"""rimeo_ppl: online inverse reinforcement learning from noisy demonstrations with a
learned observation model (RIMEO; Arora, Doshi & Banerjee, CoRL 2022), in PyTorch and Pyro.
"""

from . import metrics  # noqa: E402  (rimeo_ppl.metrics.learned_behavior_accuracy, ...)
from .data import (
    DataValidationError,
    NoisyTrajectory,
    Trajectory,
    load_trajectories,
    rollout,
    save_trajectories,
    validate_trajectories,
)
from .errors import (
    CacheError,
    ConvergenceWarning,
    CorruptFileError,
    DemonstrationHorizonWarning,
    LearnerOptionError,
    LearnerStateError,
    MCMCDiagnosticsWarning,
    NoConfidenceWarning,
    RegularizedFitWarning,
    RimeoError,
    RimeoWarning,
    SimulationError,
    UnattainableTargetError,
    UnknownMethodError,
    UnknownOptionError,
    UnsupportedError,
)
from .irl import MaxEntIRLResult, empirical_feature_expectations, maxent_irl
from .learners import (  # noqa: E402
    RIFOM,
    RIMEO,
    BayesianRIMEO,
    IncrementalLearner,
    SessionResult,
    make_learner,
)
from .mdp import FactoredMDP, MDPValidationError, TabularMDP, factored_mdp
from .planning import (
    ConvergenceError,
    SoftSolution,
    feature_expectations,
    occupancy,
    optimal_policy,
    policy_values,
    soft_bellman,
    soft_policy,
)
from .problem import TabularProblem

__version__ = "0.1.0"

__all__ = [
    "TabularProblem",
    "RIFOM",
    "RIMEO",
    "BayesianRIMEO",
    "IncrementalLearner",
    "SessionResult",
    "make_learner",
    "metrics",
    "ConvergenceError",
    "ConvergenceWarning",
    "CorruptFileError",
    "DataValidationError",
    "DemonstrationHorizonWarning",
    "LearnerOptionError",
    "LearnerStateError",
    "MCMCDiagnosticsWarning",
    "NoConfidenceWarning",
    "RegularizedFitWarning",
    "RimeoError",
    "RimeoWarning",
    "UnattainableTargetError",
    "UnknownMethodError",
    "UnknownOptionError",
    "SimulationError",
    "CacheError",
    "UnsupportedError",
    "FactoredMDP",
    "MDPValidationError",
    "MaxEntIRLResult",
    "NoisyTrajectory",
    "SoftSolution",
    "TabularMDP",
    "Trajectory",
    "empirical_feature_expectations",
    "factored_mdp",
    "feature_expectations",
    "load_trajectories",
    "maxent_irl",
    "occupancy",
    "optimal_policy",
    "policy_values",
    "rollout",
    "save_trajectories",
    "soft_bellman",
    "soft_policy",
    "validate_trajectories",
]
