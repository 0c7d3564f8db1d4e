"""Malformed specs raise one-line PolicyErrors that name the problem (every policy class)."""

from __future__ import annotations

import pytest

from isreplay.errors import PolicyError
from isreplay.policies import policy_from_spec

FSC_OK = {
    "class": "fsc",
    "action_probs": [[[0.5, 0.5], [0.1, 0.9]]],
    "memory_probs": [[[1.0, 0.0], [0.3, 0.7]]],
    "initial_memory": [1.0, 0.0],
}
TAB_OK = {"class": "tabular", "probs": [[0.5, 0.5]]}
BZ_OK = {"class": "boltzmann", "weights": [0.0, 1.0], "features": "leftright_full"}
FAC_OK = {"class": "factored", "factors": [[[0.5, 0.5], [1.0, 0.0]], [[0.2, 0.8], [0.5, 0.5]]]}
MIX_OK = {"class": "mixture", "weights": [0.5, 0.5], "components": [TAB_OK, {"class": "tabular", "probs": [[1.0, 0.0]]}]}

BAD = {
    # generic
    "not a dict": ([1, 2], "must be a JSON object"),
    "no class": ({"probs": [[1.0]]}, "unknown policy class None"),
    "unknown class": ({"class": "neural"}, "unknown policy class 'neural'"),
    # tabular
    "tabular missing": ({"class": "tabular"}, "needs a 'probs' table"),
    "tabular sum": ({"class": "tabular", "probs": [[0.5, 0.6]]}, "probs[0] sums to 1.1"),
    "tabular negative": ({"class": "tabular", "probs": [[1.5, -0.5]]}, "probs[0, 1] is negative"),
    # factored
    "factored missing": ({"class": "factored"}, "needs 'factors'"),
    "factored empty": ({"class": "factored", "factors": []}, "non-empty list of factor tables"),
    "factored not a list": ({"class": "factored", "factors": {"a": 1}}, "non-empty list of factor tables"),
    "factored sum": ({"class": "factored", "factors": [[[0.5, 0.6]], [[1.0, 0.0]]]}, "factors[0][0] sums to 1.1"),
    "factored rows": ({"class": "factored", "factors": [[[0.5, 0.5], [1.0, 0.0]], [[1.0, 0.0]]]},
                      "different numbers of observations: [2, 1]"),
    # fsc
    "fsc missing": ({k: v for k, v in FSC_OK.items() if k != "memory_probs"}, "missing 'memory_probs'"),
    "fsc sum": ({**FSC_OK, "action_probs": [[[0.5, 0.5], [0.2, 0.9]]]}, "action_probs[0, 1] sums to 1.1"),
    "fsc negative": ({**FSC_OK, "memory_probs": [[[1.0, 0.0], [1.3, -0.3]]]}, "memory_probs[0, 1, 1] is negative"),
    "fsc shape": ({**FSC_OK, "memory_probs": [[[1.0], [1.0]]]}, "memory_probs must have shape [1, 2, 2]"),
    "fsc ndim": ({**FSC_OK, "action_probs": [[0.5, 0.5]]}, "action_probs must be a non-empty array"),
    "fsc initial": ({**FSC_OK, "initial_memory": [0.2, 0.2, 0.6]}, "initial_memory must have 2 entries"),
    "fsc initial sum": ({**FSC_OK, "initial_memory": [0.2, 0.2]}, "initial_memory[] sums to 0.4"),
    "fsc text": ({**FSC_OK, "initial_memory": "uniform"}, "initial_memory must be a numeric array"),
    # boltzmann
    "boltzmann missing": ({"class": "boltzmann", "features": "robot"}, "needs a 'weights' vector"),
    "boltzmann length": ({**BZ_OK, "weights": [1.0, 2.0, 3.0]}, "weights must be a vector of 2"),
    "boltzmann features": ({**BZ_OK, "features": "pixels"}, "unknown feature map 'pixels'"),
    "boltzmann no features": ({"class": "boltzmann", "weights": [0.0, 1.0]}, "names no 'features'"),
    "boltzmann nan": ({**BZ_OK, "weights": [0.0, float("nan")]}, "non-finite"),
    "boltzmann text": ({**BZ_OK, "weights": ["a", "b"]}, "numeric vector"),
    "boltzmann bound": ({**BZ_OK, "bound": -1}, "bound must be positive"),
    "boltzmann bound text": ({**BZ_OK, "bound": "wide"}, "bound must be a number"),
    # mixture
    "mixture missing": ({"class": "mixture", "weights": [1.0]}, "missing 'components'"),
    "mixture empty": ({"class": "mixture", "weights": [], "components": []}, "non-empty list"),
    "mixture sum": ({**MIX_OK, "weights": [0.5, 0.6]}, "weights[] sums to 1.1"),
    "mixture negative": ({**MIX_OK, "weights": [1.5, -0.5]}, "weights[1] is negative"),
    "mixture count": ({**MIX_OK, "weights": [1.0]}, "2 components but 1 weights"),
    "mixture component": (
        {**MIX_OK, "components": [TAB_OK, {"class": "tabular", "probs": [[0.5, 0.6]]}]},
        "mixture component 1: probs[0] sums to 1.1",
    ),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_malformed_spec(name):
    spec, message = BAD[name]
    with pytest.raises(PolicyError) as e:
        policy_from_spec(spec)
    text = str(e.value)
    assert message in text, text
    assert "\n" not in text


@pytest.mark.parametrize("spec", [FSC_OK, TAB_OK, FAC_OK, BZ_OK, MIX_OK])
def test_valid_specs(spec):
    """The unmodified specs above are valid, so each bad one fails for its stated reason."""
    assert policy_from_spec(spec).to_spec()["class"] == spec["class"]


def test_tabular_with_params_many_equals_with_params_and_refuses_what_it_refuses():
    """TabularPolicy.with_params_many (policies built together for the bounded search)
    gives each θ's with_params table to the last bit, and None where with_params raises:
    a negative entry, a row not summing to 1, a NaN."""
    import numpy as np

    from isreplay.errors import PolicyError
    from isreplay.policies import TabularPolicy

    rng = np.random.default_rng(2)
    template = TabularPolicy.uniform(4, 3)
    good = [TabularPolicy(rng.dirichlet([1, 1, 1], size=4)).params * (1 + 1e-8) for _ in range(5)]
    bad = [np.r_[-0.1, 1.1, 0.0, good[0][3:]], np.r_[0.5, 0.6, 0.0, good[0][3:]], np.r_[np.nan, good[0][1:]]]
    got = template.with_params_many(good + bad)
    for theta, pol in zip(good, got):
        want = template.with_params(theta)
        np.testing.assert_array_equal(pol.probs, want.probs)
        np.testing.assert_array_equal(pol.log_probs, want.log_probs)
        assert not pol.probs.flags.writeable
    for theta, pol in zip(bad, got[len(good):]):
        assert pol is None
        with pytest.raises(PolicyError):
            template.with_params(theta)
