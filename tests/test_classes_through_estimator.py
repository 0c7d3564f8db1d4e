"""Every policy class as behaviour and target of the estimator (issue: memory and features)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from isreplay.api import store_info_for_env
from isreplay.cli import main
from isreplay.data import TrialBatch
from isreplay.estimators import MixtureEstimator, ReplayData
from isreplay.exact import exact_returns
from isreplay.policies import BoltzmannPolicy, FSCPolicy, MixturePolicy, TabularPolicy
from isreplay.simulate import run_trials
from isreplay.store import Store
from isreplay.worlds import finite_model, make_env

DATA = Path(__file__).resolve().parents[1] / "data" / "policies"
LU = "isreplay/LoadUnload-v0"


def _gather(env, behaviours, n_each, seed=0):
    trials, idx = [], []
    for j, b in enumerate(behaviours):
        ts = run_trials(env, b, n_each, seed=seed + 1000 * j)
        trials += ts
        idx += [j] * n_each
    batch = TrialBatch.from_trials(trials, env.action_space.n, env.observation_space.n, ("deliveries",))
    return ReplayData(batch, behaviours, np.array(idx))


def test_fsc_behaviour_equal_to_target_gives_the_mean_return():
    """Thesis §3.1.4: the same estimator with finite-state controllers; on-policy weights are 1."""
    env = make_env(LU)
    pol = FSCPolicy.random(5, 2, 2, np.random.default_rng(1))
    data = _gather(env, [pol], 40)
    mean = data.batch.returns[:, 0].mean()
    for normalized in (True, False):
        e = MixtureEstimator(normalized).estimate(pol, data).sources["deliveries"]
        assert e.value == pytest.approx(mean, rel=1e-10)
        assert e.ess == pytest.approx(40, rel=1e-10)


def test_store_with_behaviours_of_every_class_and_targets_of_every_class(tmp_path):
    env = make_env(LU, {"horizon": 15})
    model = finite_model(env)
    rng = np.random.default_rng(2)

    def table():
        return TabularPolicy(rng.dirichlet([8, 8], size=5))

    def fsc(m):
        return FSCPolicy.random(5, 2, m, rng, concentration=8.0)

    behaviours = [
        table(),
        fsc(2),
        BoltzmannPolicy.random("onehot:5:2", rng, bound=0.3),
        MixturePolicy([table(), fsc(3)], [0.4, 0.6]),
    ]
    store = Store.create(tmp_path / "s", store_info_for_env(env, LU, {"horizon": 15}, None))
    for j, b in enumerate(behaviours):
        store.append(run_trials(env, b, 150, seed=100 * j), b)
    data = store.load()
    assert store.validate() == []
    assert {type(p).__name__ for p in data.policies} == {"TabularPolicy", "FSCPolicy", "BoltzmannPolicy", "MixturePolicy"}
    targets = [
        table(),
        fsc(2),
        BoltzmannPolicy.random("onehot:5:2", rng, bound=0.3),
        MixturePolicy([behaviours[0], behaviours[1]], [0.5, 0.5]),
    ]
    for target in targets:
        e = MixtureEstimator().estimate(target, data).sources["deliveries"]
        truth = exact_returns(model, target)[0]
        assert np.isfinite(e.value) and e.ess > 20
        assert abs(e.value - truth) <= 4 * e.stderr + 0.05, (type(target).__name__, e.value, truth, e.stderr)


@pytest.mark.parametrize(
    "env_id, policy, expected",
    [
        ("isreplay/LoadUnload-v0", "loadunload-optimal-fsc2.json", 13.0),
        ("isreplay/BlindLoadUnload-v0", "blind-optimal-fsc4.json", 25.0),
        ("isreplay/LeftRightFull-v0", "leftright-full-boltzmann-optimum.json", 85.69),
        ("isreplay/LeftRight-v0", "leftright-optimum.json", 70.09),
    ],
)
def test_exact_command_reference_values(capsys, env_id, policy, expected):
    with pytest.raises(SystemExit) as exc:
        main(["exact", env_id, "--policy", str(DATA / policy), "--json"])
    out = capsys.readouterr().out
    assert exc.value.code == 0
    (value,) = [s["value"] for s in json.loads(out)["sources"].values()]
    assert value == pytest.approx(expected, abs=0.01 if expected % 1 else 1e-9)


def test_random_fsc_exact_value_matches_a_long_simulation():
    """Exact state x memory propagation vs acting through FSCPolicy.act in the env."""
    for world, n_obs in (("isreplay/LoadUnload-v0", 5), ("isreplay/BlindLoadUnload-v0", 1)):
        env = make_env(world, {"horizon": 30})
        pol = FSCPolicy.random(n_obs, 2, 3, np.random.default_rng(7))
        truth = exact_returns(finite_model(env), pol)[0]
        r = np.array([t.returns[0] for t in run_trials(env, pol, 3000, seed=5)])
        assert abs(r.mean() - truth) <= 4 * r.std(ddof=1) / np.sqrt(len(r))


def test_simulate_with_external_memory_from_the_cli(capsys, tmp_path):
    pol = tmp_path / "p.json"
    pol.write_text(json.dumps(TabularPolicy.uniform(10, 4).to_spec()))
    with pytest.raises(SystemExit) as exc:
        main(["simulate", LU, "--policy", str(pol), "--trials", "5", "--store", str(tmp_path / "s"), "--external-memory", "2", "--seed", "0"])
    assert exc.value.code == 0
    s = Store.open(tmp_path / "s")
    assert s.info.external_memory == 2 and s.info.observation_space.n == 10 and s.info.action_space.n == 4
    assert s.load().n_trials == 5
