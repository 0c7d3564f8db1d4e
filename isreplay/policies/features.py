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
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Callable, Protocol, runtime_checkable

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
)


@lru_cache(maxsize=None)
def onehot_features(n_observations: int, n_actions: int) -> ProductFeatureMap:
    """One-hot observation × one-hot action: weight ``a * X + x`` is the logit of (x, a)."""
    if n_observations < 1 or n_actions < 1:
        raise PolicyError(f"onehot features need positive sizes, got {n_observations} x {n_actions}")
    eye = np.eye(n_observations)
    return ProductFeatureMap(
        name=f"onehot:{n_observations}:{n_actions}",
        observation_features=lambda x: eye[x],
        n_observation_features=n_observations,
        action_features=np.eye(n_actions),
        n_observations=n_observations,
    )


#: Feature maps by name.
FEATURE_MAPS: dict[str, FeatureMap] = {
    LEFTRIGHT_FULL.name: LEFTRIGHT_FULL,
    ROBOT.name: ROBOT,
}

#: Parametric families, named ``"family:int:int..."``.
FEATURE_FAMILIES: dict[str, Callable[..., FeatureMap]] = {
    "onehot": onehot_features,
}

_FAMILY_NAME = re.compile(r"^([A-Za-z_][\w]*)((?::\d+)+)$")


def register_feature_map(fmap: FeatureMap) -> FeatureMap:
    """Add a feature map to :data:`FEATURE_MAPS` so specs can name it."""
    if not isinstance(fmap, FeatureMap):
        raise PolicyError(f"{fmap!r} is not a feature map")
    FEATURE_MAPS[fmap.name] = fmap
    return fmap


def get_feature_map(name: str | FeatureMap) -> FeatureMap:
    """The feature map called ``name`` (a registered map or a family like ``onehot:8:2``)."""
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
    known = ", ".join(sorted(FEATURE_MAPS) + [f"{f}:..." for f in sorted(FEATURE_FAMILIES)])
    raise PolicyError(f"unknown feature map {name!r} (known: {known})")


__all__ = [
    "FEATURE_FAMILIES",
    "FEATURE_MAPS",
    "FeatureMap",
    "LEFTRIGHT_FULL",
    "ProductFeatureMap",
    "ROBOT",
    "get_feature_map",
    "onehot_features",
    "product_features",
    "register_feature_map",
]
