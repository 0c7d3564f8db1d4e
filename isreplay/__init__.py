"""isreplay: importance-sampling policy evaluation and improvement (Shelton 2001).

The public API; see the README for the command line.
"""

from isreplay.data import Trial, TrialBatch
from isreplay.errors import EstimationError, IsReplayError, PolicyError, StoreError, WorldError
from isreplay.estimators import Estimate, MixtureEstimator, ReplayData, WeightSums
from isreplay.estimators import estimate_value_and_grad
from isreplay.evaluate import evaluate_policy
from isreplay.exact import exact_returns
from isreplay.policies import (
    BoltzmannPolicy,
    Constraints,
    Controller,
    FSCPolicy,
    MixturePolicy,
    Policy,
    TabularPolicy,
    load_policy,
    policy_from_spec,
    save_policy,
)
from isreplay.search import ConvergenceWarning, optimize_policy
from isreplay.store import Store, StoreInfo
from isreplay.surface import Axis, estimate_surface
from isreplay.worlds import WORLDS, ExternalMemory, finite_model, make_env

__version__ = "0.1.0"

__all__ = [
    "Axis",
    "BoltzmannPolicy",
    "ConvergenceWarning",
    "ExternalMemory",
    "FSCPolicy",
    "MixturePolicy",
    "WORLDS",
    "estimate_surface",
    "estimate_value_and_grad",
    "evaluate_policy",
    "exact_returns",
    "finite_model",
    "make_env",
    "optimize_policy",
    "Constraints",
    "Controller",
    "Estimate",
    "EstimationError",
    "IsReplayError",
    "MixtureEstimator",
    "Policy",
    "PolicyError",
    "ReplayData",
    "Store",
    "StoreError",
    "StoreInfo",
    "TabularPolicy",
    "Trial",
    "TrialBatch",
    "WeightSums",
    "WorldError",
    "load_policy",
    "policy_from_spec",
    "save_policy",
]
