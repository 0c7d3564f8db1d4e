"""A feature map of your own for Boltzmann policies (``--features examples/my_features.py:make``).

isreplay calls ``make()`` with no arguments; it returns a feature map (see
``isreplay/policies/features.py``). The easy way is a :class:`ProductFeatureMap`: the
observation features ψ(x) and a table of action features χ(a), whose products are the
features φ(x, a) (thesis §3.2.1). This one is for CartPole-v1 (4 numbers, 2 actions):
ψ(x) = (1, x, |x|) for the cart position x, pole angle and their velocities, and
χ(push left) = 1, χ(push right) = 0, so P(left | x) = σ(w · ψ(x)).

    isreplay learn CartPole-v1 --policy-class boltzmann \\
        --features examples/my_features.py:make --trials 100 --out p.json

A saved policy names the map by the same reference, so keep the file where it was (a
relative path is read from the current directory).
"""

import numpy as np

from isreplay.policies.features import ProductFeatureMap


def _psi(obs: np.ndarray) -> np.ndarray:
    """ψ of ``[N, 4]`` observations: a constant, the four numbers and their sizes, ``[N, 9]``."""
    return np.concatenate([np.ones((len(obs), 1)), obs, np.abs(obs)], axis=1)


def make() -> ProductFeatureMap:
    return ProductFeatureMap(
        name="cartpole_abs",  # isreplay renames it to the reference it was loaded by
        observation_features=_psi,
        n_observation_features=9,
        action_features=np.array([[1.0], [0.0]]),  # push left, push right (the reference)
        observation_dim=4,
    )
