"""Feature maps φ(x, a) for linear Boltzmann policies (thesis §3.2.1).

A feature map turns N observations into an ``[N, A, F]`` array: the feature vector
φ_{x,a} of every observation paired with every action. The thesis builds them as the
*product space* of observation features ψ(x) (d_o of them) and action features χ(a)
(d_a of them), "one for each pair of observation and action features", with value the
product: an observation with features (1, 3, 0) and an action with features (2, 5)
give φ = (2, 6, 0, 5, 15, 0), i.e. index ``j * d_o + i`` holds χ_j(a) ψ_i(x).
Features constant across actions cancel in the Boltzmann normalisation (§3.2.1), which
is why plain concatenation of observation and action features is useless.

Registered maps (:data:`FEATURE_MAPS`, looked up with :func:`get_feature_map`):

* ``"leftright_full"``: the fully observable left-right world (§3.2.2): ψ(x) = (x, 1)
  for cell x of 8, χ(left) = 0, χ(right) = 1, so φ(x, left) = (0, 0),
  φ(x, right) = (x, 1) and P(right | x) = σ(w₁ x + w₂).
* ``"robot"``: the robot collision world (§4.3.2): ψ(x, y) = (1, x, y) of the
  continuous position, χ(a) = (is_left, is_right) over the actions left/right/down,
  6 features; "down" is the reference action with φ = 0.
* ``"onehot:X:A"`` (a family, parsed from the name): one-hot observation × one-hot
  action, X·A features, as expressive as a table (the weight of (x, a) is the logit).
* ``"linear:D:A"`` (a family): the robot's map generalised to any box observation of
  D numbers and A actions: ψ(x) = (1, x₁, …, x_D), χ(a) = the indicators of actions
  0..A−2, so φ(x, a) holds (1, x) in block a for a < A−1 and φ(x, A−1) = 0 (the last
  action is the reference, its logit 0); (A−1)(D+1) features, and
  π(a | x) ∝ exp(w_a · (1, x)). ``"linear:2:3"`` equals ``"robot"``. A bare
  ``"linear"`` or ``"onehot"`` takes its sizes from the world's spaces
  (:func:`resolve_feature_name`).

Sizes are bounded: the features of one observation, A × F numbers, may not exceed
:data:`MAX_FEATURE_ENTRIES` (10⁷), so ``onehot:X:A`` needs X·A² ≤ 10⁷ and
``linear:D:A`` needs A(A−1)(D+1) ≤ 10⁷; larger sizes are refused with a
:class:`PolicyError` before anything is allocated (a tabular policy suits large
discrete worlds).

A feature map of your own. Name it as ``"package.module:callable"`` or
``"path/to/file.py:callable"`` (resolved by :mod:`isreplay.worlds.loading`; a
relative path is read from the current directory). The callable takes no arguments
and returns a :class:`FeatureMap`: any object with ``n_actions``, ``n_features``,
``n_observations`` (an int for a discrete space, ``None`` for box observations) and
``features(observations) -> [N, A, F]``; a :class:`ProductFeatureMap` built from ψ and
χ is the easy way (``examples/my_features.py``). Its ``name`` becomes the reference
itself, so a saved policy spec names where to load the map from again.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, Callable, Protocol, runtime_checkable

import numpy as np

from isreplay.errors import PolicyError


@runtime_checkable
class FeatureMap(Protocol):
    """What a Boltzmann policy needs of its features.

    ``n_observations`` is the size of a discrete observation space, or ``None`` when
    observations are continuous vectors (then ``features`` takes an ``[N, d]`` array).
    """

    name: str
    n_actions: int
    n_features: int
    n_observations: int | None

    def features(self, observations: np.ndarray) -> np.ndarray:
        """φ of every observation with every action, ``[N, A, F]``."""
        ...


def product_features(observation_features: np.ndarray, action_features: np.ndarray) -> np.ndarray:
    """The product-space features of thesis §3.2.1.

    ``observation_features`` ψ is ``[N, d_o]``, ``action_features`` χ is ``[A, d_a]``;
    returns φ ``[N, A, d_a * d_o]`` with φ[n, a, j * d_o + i] = χ[a, j] ψ[n, i].
    """
    psi = np.asarray(observation_features, dtype=float)
    chi = np.asarray(action_features, dtype=float)
    phi = chi[None, :, :, None] * psi[:, None, None, :]
    return phi.reshape(psi.shape[0], chi.shape[0], chi.shape[1] * psi.shape[1])


@dataclass(frozen=True, eq=False)
class ProductFeatureMap:
    """A product-space feature map (thesis §3.2.1) from ψ(x) and a table χ(a).

    ``observation_features`` maps validated observations (int64 ``[N]`` for a
    discrete space, float64 ``[N, observation_dim]`` for a continuous one) to ψ
    ``[N, n_observation_features]``; ``action_features`` is χ, ``[A, d_a]``.
    """

    name: str
    observation_features: Callable[[np.ndarray], np.ndarray]
    n_observation_features: int
    action_features: np.ndarray
    n_observations: int | None = None
    observation_dim: int | None = None
    #: the half-width of the weight box that search uses by default with these features
    #: (``None``: the Boltzmann default, 2, as in thesis §3.2.2)
    weight_bound: float | None = None
    _chi: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        chi = np.array(self.action_features, dtype=float, ndmin=2)
        chi.setflags(write=False)
        object.__setattr__(self, "_chi", chi)
        if (self.n_observations is None) == (self.observation_dim is None):
            raise PolicyError(f"feature map {self.name!r} needs exactly one of n_observations, observation_dim")

    @property
    def n_actions(self) -> int:
        return self._chi.shape[0]

    @property
    def n_features(self) -> int:
        return self._chi.shape[1] * self.n_observation_features

    def check_observations(self, observations: np.ndarray) -> np.ndarray:
        """The observations as a validated array, or :class:`PolicyError`."""
        obs = np.asarray(observations)
        if self.n_observations is not None:
            if obs.ndim != 1 or (obs.size and not np.issubdtype(obs.dtype, np.integer)):
                raise PolicyError(
                    f"feature map {self.name!r} needs a vector of integer observations, "
                    f"got {obs.dtype} array of shape {list(obs.shape)}"
                )
            obs = obs.astype(np.int64, copy=False)
            if obs.size and (obs.min() < 0 or obs.max() >= self.n_observations):
                bad = obs[(obs < 0) | (obs >= self.n_observations)][0]
                raise PolicyError(f"observation {bad} is outside 0..{self.n_observations - 1} of feature map {self.name!r}")
            return obs
        if obs.ndim != 2 or obs.shape[1] != self.observation_dim:
            raise PolicyError(
                f"feature map {self.name!r} needs observations of shape [N, {self.observation_dim}], "
                f"got shape {list(obs.shape)}"
            )
        return obs.astype(np.float64, copy=False)

    def features(self, observations: np.ndarray) -> np.ndarray:
        obs = self.check_observations(observations)
        psi = self.observation_features(obs)
        return product_features(psi, self._chi)


# ---------------------------------------------------------------------- the maps
def _leftright_obs(x: np.ndarray) -> np.ndarray:
    return np.stack([x.astype(float), np.ones(len(x))], axis=1)


def _robot_obs(xy: np.ndarray) -> np.ndarray:
    return np.concatenate([np.ones((len(xy), 1)), xy], axis=1)


LEFTRIGHT_FULL = ProductFeatureMap(
    name="leftright_full",
    observation_features=_leftright_obs,
    n_observation_features=2,
    action_features=np.array([[0.0], [1.0]]),  # left, right
    n_observations=8,
)

ROBOT = ProductFeatureMap(
    name="robot",
    observation_features=_robot_obs,
    n_observation_features=3,
    action_features=np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]),  # left, right, down
    observation_dim=2,
    # the reference frontier of shared/worlds.md is for |w| <= 20: the constrained optima
    # are near-deterministic thresholds, out of reach in the default [-2, 2] box
    weight_bound=20.0,
)


#: The most numbers in the features of one observation (A actions × F features).
MAX_FEATURE_ENTRIES = 10**7


def check_feature_size(name: str, n_actions: int, n_features: int) -> None:
    """Refuse a feature map whose one-observation block, A × F, exceeds :data:`MAX_FEATURE_ENTRIES`."""
    if n_actions * n_features > MAX_FEATURE_ENTRIES:
        raise PolicyError(
            f"feature map {name!r} has {n_features} features x {n_actions} actions = "
            f"{n_actions * n_features} numbers per observation, more than the limit of {MAX_FEATURE_ENTRIES}"
            " (use a tabular policy for large discrete worlds)"
        )


def _onehot_rows(n: int) -> Callable[[np.ndarray], np.ndarray]:
    def rows(x: np.ndarray) -> np.ndarray:
        out = np.zeros((len(x), n))
        out[np.arange(len(x)), x] = 1.0
        return out

    return rows


@lru_cache(maxsize=None)
def onehot_features(n_observations: int, n_actions: int) -> ProductFeatureMap:
    """One-hot observation × one-hot action: weight ``a * X + x`` is the logit of (x, a)."""
    name = f"onehot:{n_observations}:{n_actions}"
    if n_observations < 1 or n_actions < 1:
        raise PolicyError(f"onehot features need positive sizes, got {n_observations} x {n_actions}")
    check_feature_size(name, n_actions, n_observations * n_actions)
    return ProductFeatureMap(
        name=name,
        observation_features=_onehot_rows(n_observations),
        n_observation_features=n_observations,
        action_features=np.eye(n_actions),
        n_observations=n_observations,
    )


def _affine_obs(x: np.ndarray) -> np.ndarray:
    return np.concatenate([np.ones((len(x), 1)), x], axis=1)


@lru_cache(maxsize=None)
def linear_features(observation_dim: int, n_actions: int) -> ProductFeatureMap:
    """ψ(x) = (1, x₁..x_D) × χ(a) = indicators of all actions but the last (thesis §3.2.1).

    φ(x, a)[j (D+1) + i] = [a = j] ψ_i(x) for j < A−1, so the logit of action a < A−1 is
    w_a · (1, x) and that of the last action is 0; F = (A−1)(D+1).
    """
    name = f"linear:{observation_dim}:{n_actions}"
    if observation_dim < 1 or n_actions < 2:
        raise PolicyError(
            f"linear features need an observation of at least 1 number and at least 2 actions, got {name!r}"
        )
    check_feature_size(name, n_actions, (n_actions - 1) * (observation_dim + 1))
    return ProductFeatureMap(
        name=name,
        observation_features=_affine_obs,
        n_observation_features=observation_dim + 1,
        action_features=np.eye(n_actions)[:, : n_actions - 1],
        observation_dim=observation_dim,
    )


#: Feature maps by name.
FEATURE_MAPS: dict[str, FeatureMap] = {
    LEFTRIGHT_FULL.name: LEFTRIGHT_FULL,
    ROBOT.name: ROBOT,
}

#: Parametric families, named ``"family:int:int..."``.
FEATURE_FAMILIES: dict[str, Callable[..., FeatureMap]] = {
    "onehot": onehot_features,
    "linear": linear_features,
}

_FAMILY_NAME = re.compile(r"^([A-Za-z_][\w]*)((?::\d+)+)$")


def register_feature_map(fmap: FeatureMap) -> FeatureMap:
    """Add a feature map to :data:`FEATURE_MAPS` so specs can name it."""
    if not isinstance(fmap, FeatureMap):
        raise PolicyError(f"{fmap!r} is not a feature map")
    FEATURE_MAPS[fmap.name] = fmap
    return fmap


def resolve_feature_name(
    name: str, n_observations: int | None, observation_dim: int | None, n_actions: int
) -> str:
    """Fill in the sizes of a bare family name from the world's spaces.

    ``"onehot"`` becomes ``"onehot:X:A"`` for a discrete space of X observations and
    ``"linear"`` becomes ``"linear:D:A"`` for box observations of D numbers; any other
    name is returned as it is.

    Raises:
        PolicyError: a bare family that does not fit the space.
    """
    if name == "onehot":
        if n_observations is None:
            raise PolicyError("onehot features need a discrete observation space; use --features linear for box observations")
        return f"onehot:{n_observations}:{n_actions}"
    if name == "linear":
        if observation_dim is None:
            raise PolicyError("linear features need box observations; use --features onehot for a discrete space")
        return f"linear:{observation_dim}:{n_actions}"
    return name


class _NamedFeatureMap:
    """A user's feature map under the reference it was loaded by (so specs name it)."""

    def __init__(self, name: str, inner: FeatureMap):
        self.name = name
        self._inner = inner
        self.n_actions = int(inner.n_actions)
        self.n_features = int(inner.n_features)
        self.n_observations = None if inner.n_observations is None else int(inner.n_observations)

    def features(self, observations: np.ndarray) -> np.ndarray:
        return self._inner.features(observations)


#: Feature maps loaded from references, by reference (and, for files, path and mtime).
_LOADED: dict[Any, FeatureMap] = {}


def _check_loaded(ref: str, fmap: Any) -> FeatureMap:
    if not isinstance(fmap, FeatureMap):
        raise PolicyError(
            f"feature map {ref!r}: the callable returned {type(fmap).__name__}, not a feature map "
            "(an object with name, n_actions, n_features, n_observations and features())"
        )
    sizes = (fmap.n_actions, fmap.n_features)
    if not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in sizes) or fmap.n_actions < 1 \
            or fmap.n_features < 0:
        raise PolicyError(f"feature map {ref!r}: n_actions and n_features must be integers (>= 1, >= 0), got {sizes}")
    x = fmap.n_observations
    if x is not None and (isinstance(x, bool) or not isinstance(x, (int, np.integer)) or x < 1):
        raise PolicyError(f"feature map {ref!r}: n_observations must be a positive integer or None, got {x!r}")
    check_feature_size(ref, int(fmap.n_actions), int(fmap.n_features))
    return fmap if fmap.name == ref else _NamedFeatureMap(ref, fmap)


def load_feature_map(ref: str) -> FeatureMap:
    """The feature map made by ``callable()`` for ``"module:callable"`` or ``"file.py:callable"``.

    Loaded once per reference (a file again when it changes); see the module docstring
    for the contract.

    Raises:
        PolicyError: the module or file cannot be loaded, has no such callable, or the
            callable fails or returns something that is not a feature map.
    """
    from isreplay.worlds.loading import load_module, split_reference

    left, attr, is_file = split_reference(ref)
    if not left:
        raise PolicyError(f"feature map {ref!r} must be 'module:callable' or 'path/to/file.py:callable'")
    key: Any = ref
    if is_file:
        try:
            key = (ref, os.path.realpath(left), os.stat(left).st_mtime_ns)
        except OSError:
            pass  # load_module names the problem
    if key in _LOADED:
        return _LOADED[key]
    try:
        module = load_module(left, is_file, PolicyError)
    except PolicyError as e:
        raise PolicyError(f"feature map {ref!r}: {e}") from None
    factory = getattr(module, attr, None)
    if factory is None:
        raise PolicyError(f"feature map {ref!r}: {'file' if is_file else 'module'} {left!r} has no attribute {attr!r}")
    if not callable(factory):
        raise PolicyError(f"feature map {ref!r}: {attr!r} is not callable")
    try:
        fmap = factory()
    except PolicyError as e:
        raise PolicyError(f"feature map {ref!r}: {e}") from None
    except Exception as e:  # the user's code: any failure becomes one line
        raise PolicyError(f"feature map {ref!r}: {attr}() failed: {type(e).__name__}: {e}") from None
    fmap = _check_loaded(ref, fmap)
    _LOADED[key] = fmap
    return fmap


def get_feature_map(name: str | FeatureMap) -> FeatureMap:
    """The feature map called ``name``.

    A registered map (:data:`FEATURE_MAPS`), a family with its sizes (``"onehot:8:2"``,
    ``"linear:4:2"``), or a reference to user code (``"module:callable"``,
    ``"path/to/file.py:callable"``, :func:`load_feature_map`).
    """
    if isinstance(name, FeatureMap) and not isinstance(name, str):
        return name
    if not isinstance(name, str):
        raise PolicyError(f"a feature map name must be a string, got {type(name).__name__}")
    if name in FEATURE_MAPS:
        return FEATURE_MAPS[name]
    m = _FAMILY_NAME.match(name)
    if m and m.group(1) in FEATURE_FAMILIES:
        args = [int(v) for v in m.group(2)[1:].split(":")]
        try:
            return FEATURE_FAMILIES[m.group(1)](*args)
        except TypeError:
            raise PolicyError(f"feature family {m.group(1)!r} does not take {len(args)} sizes ({name!r})") from None
    family = name.partition(":")[0]
    if family in FEATURE_FAMILIES:
        sizes = "X:A (X observations" if family == "onehot" else "D:A (D numbers observed"
        raise PolicyError(f"feature family {family!r} needs its sizes, as {family}:{sizes}, A actions), got {name!r}")
    if ":" in name:
        return load_feature_map(name)
    known = ", ".join(sorted(FEATURE_MAPS) + [f"{f}:..." for f in sorted(FEATURE_FAMILIES)])
    raise PolicyError(f"unknown feature map {name!r} (known: {known}; or 'module:callable', 'path/to/file.py:callable')")


__all__ = [
    "FEATURE_FAMILIES",
    "FEATURE_MAPS",
    "FeatureMap",
    "LEFTRIGHT_FULL",
    "ProductFeatureMap",
    "ROBOT",
    "MAX_FEATURE_ENTRIES",
    "check_feature_size",
    "get_feature_map",
    "linear_features",
    "load_feature_map",
    "onehot_features",
    "product_features",
    "register_feature_map",
    "resolve_feature_name",
]


# ---------------------------------------------------------------------- market-maker (thesis §5.2.3)
def _market_obs(x: np.ndarray) -> np.ndarray:
    """ψ(x) = (1, imbalance) for the clipped-imbalance observation x = imbalance + 3 (0..6)."""
    return np.stack([np.ones(len(x)), x.astype(float) - 3.0], axis=1)


#: The four features of thesis §5.2.3 for the basic market world's imbalance observation:
#: "1 and the imbalance if the action was to lower the price", "1 and the imbalance if the
#: action was to raise the price", otherwise 0 (hold is the reference action, φ = 0):
#: φ(x, lower) = (1, i, 0, 0), φ(x, hold) = 0, φ(x, raise) = (0, 0, 1, i).
MARKET = ProductFeatureMap(
    name="market",
    observation_features=_market_obs,
    n_observation_features=2,
    action_features=np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]]),  # lower, hold, raise
    n_observations=7,
    # a threshold policy is a step in the imbalance: near-deterministic steps need
    # weights of several units (logit 5 - 10 i), out of reach in the default [-2, 2] box
    weight_bound=10.0,
)
FEATURE_MAPS[MARKET.name] = MARKET
__all__.append("MARKET")
