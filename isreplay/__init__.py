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

#: Public names imported on first use, so that ``import isreplay`` (and every CLI
#: command) does not pay for polars and the importers.
_LAZY = {
    "PerDecisionEstimator": "isreplay.per_decision",
    "export_minari": "isreplay.io",
    "export_steps": "isreplay.io",
    "import_minari": "isreplay.io",
    "import_steps": "isreplay.io",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'isreplay' has no attribute {name!r}")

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
    "PerDecisionEstimator",
    "export_minari",
    "export_steps",
    "import_minari",
    "import_steps",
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
