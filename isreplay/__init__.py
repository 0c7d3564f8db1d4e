"""isreplay: importance-sampling policy evaluation and improvement (Shelton 2001).

The public API; see the README for the command line.
"""

from isreplay.data import Trial, TrialBatch
from isreplay.errors import EstimationError, IsReplayError, PolicyError, StoreError, WorldError
from isreplay.estimators import Estimate, MixtureEstimator, ReplayData, WeightSums
from isreplay.policies import (
    Constraints,
    Controller,
    Policy,
    TabularPolicy,
    load_policy,
    policy_from_spec,
    save_policy,
)
from isreplay.store import Store, StoreInfo

__version__ = "0.1.0"

__all__ = [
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
