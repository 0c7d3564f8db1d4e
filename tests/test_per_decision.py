"""Per-decision importance sampling with mixture denominators (isreplay.per_decision).

Exact checks in the style of tests/test_estimators.py: unbiasedness of the unnormalised
per-decision estimator by enumerating every data set of a 3-step left-right world, a
fast implementation against a plain loop, prefix likelihoods against the likelihoods of
truncated trials, and the CLI's JSON shape.
"""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
from scipy.special import logsumexp

from isreplay.cli import main
from isreplay.data import Trial, TrialBatch, segment_cumsum
from isreplay.errors import EstimationError, PolicyError
from isreplay.estimators import MixtureEstimator, ReplayData
from isreplay.exact import exact_returns
from isreplay.per_decision import PerDecisionEstimator, compute_prefix_log_density
from isreplay.policies import BoltzmannPolicy, FactoredPolicy, FSCPolicy, MixturePolicy, TabularPolicy
from isreplay.worlds import finite_model, make_env

from helpers import random_trials

PDN, PDU = PerDecisionEstimator(normalized=True), PerDecisionEstimator(normalized=False)


def leftright(p0: float, p1: float) -> TabularPolicy:
    return TabularPolicy([[p0, 1 - p0], [p1, 1 - p1]])


def _policies(rng, n_obs=3, n_act=2):
    return {
        "tabular": TabularPolicy.random(n_obs, n_act, rng),
        "factored": FactoredPolicy.random(n_obs, [n_act], rng),
        "fsc": FSCPolicy.random(n_obs, n_act, 3, rng),
        "boltzmann": BoltzmannPolicy.random(f"onehot:{n_obs}:{n_act}", rng),
        "mixture": MixturePolicy([TabularPolicy.random(n_obs, n_act, rng), FSCPolicy.random(n_obs, n_act, 2, rng)],
                                 [0.35, 0.65]),
    }


@pytest.mark.parametrize("kind", ["tabular", "factored", "fsc", "boltzmann", "mixture"])
def test_prefix_likelihood_is_the_likelihood_of_each_truncated_trial(kind):
    """log A_t(h, π) equals log A of the trial cut after step t, for every class; the last
    step's is log A(h, π)."""
    rng = np.random.default_rng(11)
    pol = _policies(rng)[kind]
    batch = TrialBatch.from_trials(random_trials(rng, 15, n_obs=3, n_act=2, t_max=9), 2, 3)
    pre = pol.prefix_log_likelihood(batch)
    assert pre.shape == (batch.n_steps_total,)
    np.testing.assert_allclose(pre[batch.offsets[1:] - 1], pol.log_likelihood(batch), rtol=1e-12, atol=1e-12)
    cut = [Trial(t.observations[: s + 1], t.actions[: s + 1], t.rewards[: s + 1])
           for t in (batch.trial(i) for i in range(batch.n_trials)) for s in range(t.n_steps)]
    ref = pol.log_likelihood(TrialBatch.from_trials(cut, 2, 3))
    np.testing.assert_allclose(pre, ref, rtol=1e-12, atol=1e-12)


def test_segment_cumsum_restarts_per_trial_and_propagates_impossible_steps():
    v = np.array([1.0, 2.0, -np.inf, 4.0, 5.0, 6.0])
    out = segment_cumsum(v, np.array([0, 2, 4, 4, 6]))
    assert out.tolist() == [1.0, 3.0, -np.inf, -np.inf, 5.0, 11.0]


def test_prefix_likelihood_of_a_zero_probability_action_is_minus_inf_from_then_on():
    pol = TabularPolicy([[1.0, 0.0], [0.5, 0.5]])
    batch = TrialBatch.from_trials([Trial(np.array([1, 0, 1]), np.array([0, 1, 1]), np.zeros((3, 1)))], 2, 2)
    for p in (pol, FSCPolicy.from_reactive(pol.probs)):
        pre = p.prefix_log_likelihood(batch)
        assert pre[0] == pytest.approx(np.log(0.5)) and pre[1] == -np.inf and pre[2] == -np.inf


def _histories(model, horizon):
    start = int(np.argmax(model.initial))
    for actions in itertools.product(range(model.transitions.shape[1]), repeat=horizon):
        s, obs, rew = start, [], []
        for a in actions:
            obs.append(int(np.argmax(model.observations[s])))
            s2 = int(np.argmax(model.transitions[s, a]))
            rew.append(model.rewards[s, a, s2])
            s = s2
        yield Trial(np.array(obs), np.array(actions), np.array(rew))


@pytest.mark.parametrize("target_kind", ["tabular", "fsc"])
def test_unnormalized_per_decision_is_exactly_unbiased_by_enumeration(target_kind):
    """E[R̂] = R(π) exactly: every pair of 3-step left-right histories, one from each of two
    behaviour policies (a table and a 2-state controller), weighted by its probability."""
    env = make_env("isreplay/LeftRight-v0", {"horizon": 3})
    model = finite_model(env)
    assert np.all(model.transitions.max(axis=2) == 1)  # deterministic: histories = action sequences
    hs = list(_histories(model, 3))
    rng = np.random.default_rng(5)
    behaviours = [leftright(0.3, 0.6), FSCPolicy.random(2, 2, 2, rng)]
    target = leftright(0.45, 0.9) if target_kind == "tabular" else FSCPolicy.random(2, 2, 2, rng)
    single = TrialBatch.from_trials(hs, 2, 2)
    probs = np.exp(np.stack([b.log_likelihood(single) for b in behaviours]))
    assert probs.sum(axis=1) == pytest.approx([1.0, 1.0])
    expectation = 0.0
    for i, j in itertools.product(range(len(hs)), repeat=2):
        data = ReplayData(TrialBatch.from_trials([hs[i], hs[j]], 2, 2), behaviours, np.array([0, 1]))
        expectation += probs[0, i] * probs[1, j] * PDU.estimate(target, data).value()
    truth = exact_returns(model, target)[0]
    assert expectation == pytest.approx(truth, abs=1e-12)
    # one behaviour policy, one trial: the plain per-decision estimator, unbiased too
    one = sum(probs[0, i] * PDU.estimate(target, ReplayData(TrialBatch.from_trials([hs[i]], 2, 2), behaviours[:1],
                                                              np.zeros(1, int))).value() for i in range(len(hs)))
    assert one == pytest.approx(truth, abs=1e-12)


def _plain_per_decision(batch, policies, index, target):
    """Reference: loops over trials, steps and behaviour trials with explicit products."""
    n = batch.n_trials

    def prefix(pol, t, s):  # log A_s(h, pol) by truncating the trial
        cut = TrialBatch.from_trials([Trial(t.observations[: s + 1], t.actions[: s + 1], t.rewards[: s + 1])],
                                     batch.n_actions, batch.n_observations, batch.sources)
        return float(pol.log_likelihood(cut)[0])

    t_max = int(batch.lengths.max())
    lw = np.full((n, t_max), np.nan)  # absorbed: an ended trial keeps its last weight
    r = np.zeros((n, t_max, len(batch.sources)))
    for i in range(n):
        t = batch.trial(i)
        for s in range(t_max):
            if s < t.n_steps:
                dens = logsumexp([prefix(policies[index[j]], t, s) for j in range(n)]) - np.log(n)
                lw[i, s] = prefix(target, t, s) - dens
                r[i, s] = t.rewards[s]
            else:
                lw[i, s] = lw[i, s - 1] if s > 0 else 0.0
    w = np.exp(lw)
    unnorm = (w[:, :, None] * r).sum(axis=(0, 1)) / n
    d = w.sum(axis=0)
    norm = ((w[:, :, None] * r).sum(axis=0) / d[:, None]).sum(axis=0)
    mu = (w[:, :, None] * r).sum(axis=0) / d[:, None]
    psi = ((w[:, :, None] * r - w[:, :, None] * mu[None]) / d[None, :, None]).sum(axis=1)
    y = (w[:, :, None] * r).sum(axis=1)
    ess = (d**2 / (w**2).sum(axis=0)).min()
    return unnorm, norm, np.sqrt((psi**2).sum(axis=0)), y.std(axis=0, ddof=1) / np.sqrt(n), ess


def test_vectorised_per_decision_equals_a_plain_loop():
    """Ragged trials, two sources, behaviour policies of three classes with repeats."""
    rng = np.random.default_rng(8)
    trials = random_trials(rng, 9, n_obs=3, n_act=2, k=2, t_max=6)
    batch = TrialBatch.from_trials(trials, 2, 3, ("a", "b"))
    pols = [TabularPolicy.random(3, 2, rng), FSCPolicy.random(3, 2, 2, rng), FactoredPolicy.random(3, [2], rng)]
    index = np.array([0, 1, 2, 0, 0, 1, 2, 2, 0])
    data = ReplayData(batch, pols, index)
    for target in (TabularPolicy.random(3, 2, rng), FSCPolicy.random(3, 2, 3, rng)):
        unnorm, norm, se_n, se_u, ess = _plain_per_decision(batch, pols, index, target)
        en, eu = PDN.estimate(target, data), PDU.estimate(target, data)
        for k, name in enumerate(("a", "b")):
            assert en.sources[name].value == pytest.approx(norm[k], rel=1e-10)
            assert eu.sources[name].value == pytest.approx(unnorm[k], rel=1e-10)
            assert en.sources[name].stderr == pytest.approx(se_n[k], rel=1e-9)
            assert eu.sources[name].stderr == pytest.approx(se_u[k], rel=1e-9)
        assert en.sources["a"].ess == pytest.approx(ess, rel=1e-10)


def test_one_step_trials_reduce_to_eqs_2_1_and_2_2():
    """With one decision per trial the prefix is the trial: per-decision = eqs. 2.1/2.2."""
    rng = np.random.default_rng(2)
    trials = random_trials(rng, 40, n_obs=3, n_act=2, k=1, t_max=1)
    batch = TrialBatch.from_trials(trials, 2, 3)
    pols = [TabularPolicy.random(3, 2, rng) for _ in range(3)]
    data = ReplayData(batch, pols, rng.integers(0, 3, 40))
    target = TabularPolicy.random(3, 2, rng)
    for pd, mix in ((PDN, MixtureEstimator(True)), (PDU, MixtureEstimator(False))):
        a, b = pd.estimate(target, data).sources["reward"], mix.estimate(target, data).sources["reward"]
        for f in ("value", "stderr", "ess", "sum_sq_weights", "max_weight_share", "return_ess"):
            assert getattr(a, f) == pytest.approx(getattr(b, f), rel=1e-10), f


def test_on_policy_per_decision_is_the_mean_return():
    env = make_env("isreplay/LeftRight-v0", {"horizon": 20})
    from isreplay.simulate import run_trials

    pol = leftright(0.3, 0.7)
    trials = run_trials(env, pol, 30, seed=1)
    data = ReplayData(TrialBatch.from_trials(trials, 2, 2), [pol], np.zeros(30, int))
    mean = data.batch.returns[:, 0].mean()
    for est in (PDN, PDU):
        e = est.estimate(pol, data).sources["reward"]
        assert e.value == pytest.approx(mean, rel=1e-12) and e.ess == pytest.approx(30, rel=1e-12)


def test_no_underflow_for_10000_step_trials():
    rng = np.random.default_rng(3)
    trials = [Trial(rng.integers(0, 2, 10_000), rng.integers(0, 2, 10_000), rng.integers(0, 2, (10_000, 1)).astype(float))
              for _ in range(4)]
    data = ReplayData(TrialBatch.from_trials(trials, 2, 2), [leftright(0.5, 0.5), leftright(0.45, 0.55)],
                      np.array([0, 1, 0, 1]))
    for est in (PDN, PDU):
        e = est.estimate(leftright(0.4, 0.6), data).sources["reward"]
        assert np.isfinite(e.value) and np.isfinite(e.stderr) and e.ess >= 1 - 1e-9


def test_trials_with_only_logged_propensities_are_refused():
    batch = TrialBatch.from_trials(random_trials(np.random.default_rng(0), 3), 2, 2)
    data = ReplayData(batch, [None], np.zeros(3, int), logged_logp=np.full(3, -1.0))
    with pytest.raises(EstimationError, match="only logged propensities"):
        compute_prefix_log_density(data)


def test_a_class_without_prefix_likelihoods_says_so():
    from isreplay.policies.base import Policy

    class Bare(TabularPolicy):
        kind = "bare"
        prefix_log_likelihood = Policy.prefix_log_likelihood

    with pytest.raises(PolicyError, match="has no prefix likelihoods"):
        Bare([[0.5, 0.5]]).prefix_log_likelihood(TrialBatch.from_trials([], 2, 1))


def test_degenerate_target_gives_null_numbers():
    """A target that cannot take a logged action at step 0 gives every weight zero."""
    batch = TrialBatch.from_trials([Trial(np.array([0, 0]), np.array([1, 1]), np.ones((2, 1)))], 2, 2)
    data = ReplayData(batch, [leftright(0.5, 0.5)], np.zeros(1, int))
    e = PDN.estimate(leftright(1.0, 0.5), data)
    assert e.degenerate and np.isnan(e.sources["reward"].value)
    assert e.to_dict()["sources"]["reward"]["value"] is None


def test_cli_estimate_per_decision_json_has_the_shape_of_the_others(tmp_path, capsys):
    store, target = tmp_path / "s", tmp_path / "t.json"
    target.write_text(json.dumps(leftright(0.35, 0.8).to_spec()))
    beh = tmp_path / "b.json"
    beh.write_text(json.dumps(leftright(0.4, 0.6).to_spec()))
    with pytest.raises(SystemExit) as ex:
        main(["simulate", "isreplay/LeftRight-v0", "--policy", str(beh), "--store", str(store), "--trials", "30",
              "--seed", "1", "--env-kwargs", '{"horizon": 10}'])
    assert ex.value.code == 0
    capsys.readouterr()
    out = {}
    for name in ("normalized", "per-decision-normalized", "per-decision-unnormalized"):
        with pytest.raises(SystemExit) as ex:
            main(["estimate", str(store), "--target", str(target), "--estimator", name, "--json"])
        assert ex.value.code == 0
        out[name] = json.loads(capsys.readouterr().out)
    shape = lambda d: (sorted(d), {k: sorted(v) for k, v in d["sources"].items()})  # noqa: E731
    assert shape(out["per-decision-normalized"]) == shape(out["normalized"])
    assert out["per-decision-unnormalized"]["estimator"] == "per-decision-unnormalized"
    exact = exact_returns(finite_model(make_env("isreplay/LeftRight-v0", {"horizon": 10})), leftright(0.35, 0.8))[0]
    for name, d in out.items():
        s = d["sources"]["reward"]
        assert abs(s["value"] - exact) < 5 * s["stderr"], (name, s, exact)


def _bench(name):
    import importlib
    import sys
    from pathlib import Path

    bench = str(Path(__file__).resolve().parents[1] / "benchmarks")
    if bench not in sys.path:
        sys.path.insert(0, bench)
    return importlib.import_module(name)


def test_fig2_2_shortcut_equals_the_library_estimators_on_real_trials():
    """benchmarks/fig2_2.py estimates from counts and returns only; on trials simulated as
    a TrialBatch (benchmarks/per_decision_variance.py's simulator) its differences equal
    MixtureEstimator's, and the counts simulator's mean return is the exact one."""
    fig, pdv = _bench("fig2_2"), _bench("per_decision_variance")
    model = finite_model(make_env("isreplay/LeftRight-v0"))
    rng = np.random.default_rng(0)
    batch = pdv.simulate(model, fig.table(*fig.BEHAVIOUR), 40, rng)
    dn, du, _ = fig.difference_estimates(batch.counts_dense, batch.returns[:, 0], 4, 10)
    for i in range(4):
        data = ReplayData(batch.subset(slice(10 * i, 10 * (i + 1))), [fig.table(*fig.BEHAVIOUR)], np.zeros(10, int))
        for est, got in ((MixtureEstimator(True), dn[i]), (MixtureEstimator(False), du[i])):
            want = est.estimate(fig.table(*fig.TARGET_A), data).value() - est.estimate(fig.table(*fig.TARGET_B), data).value()
            assert got == pytest.approx(want, rel=1e-10, abs=1e-10)
    counts, ret = fig.simulate_counts(model, fig.table(*fig.BEHAVIOUR), 4000, rng)
    assert np.all(counts.sum(axis=1) == 100)
    exact = exact_returns(model, fig.table(*fig.BEHAVIOUR))[0]
    assert abs(ret.mean() - exact) < 4 * ret.std() / np.sqrt(len(ret))
    for b in (fig.table(*fig.BEHAVIOUR), FSCPolicy.random(2, 2, 2, rng)):
        r = pdv.simulate(model, b, 4000, rng).returns[:, 0]
        assert abs(r.mean() - exact_returns(model, b)[0]) < 4 * r.std() / np.sqrt(len(r))


def test_prefix_denominators_in_chunks_equal_one_pass(monkeypatch):
    """Trial chunks and blocks of one behaviour policy give the same prefix densities."""
    import isreplay.per_decision as pd

    rng = np.random.default_rng(9)
    batch = TrialBatch.from_trials(random_trials(rng, 30, n_obs=3, n_act=2, t_max=8), 2, 3)
    pols = [TabularPolicy.random(3, 2, rng) for _ in range(4)] + [FSCPolicy.random(3, 2, 2, rng)]
    index = rng.integers(0, 5, 30)
    whole = compute_prefix_log_density(ReplayData(batch, pols, index))
    monkeypatch.setattr(pd, "DEFAULT_CHUNK_TRIALS", 7)
    chunked = compute_prefix_log_density(ReplayData(batch, pols, index, chunk_policies=1))
    np.testing.assert_allclose(chunked, whole, rtol=1e-13, atol=1e-13)
