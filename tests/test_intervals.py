"""Confidence intervals and the safety test (issue 14; isreplay.intervals).

Differential tests (cleanrl style): the vectorised resampled mixture denominators and
leave-one-out estimates equal a direct recomputation on the resampled data; the CLI
carries the intervals into --json and the text; HCOPE's bound is below the exact
value and uses the stated return range; the safety test refuses what the data cannot
support and otherwise returns a policy whose held-out bound meets the constraint.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.special import logsumexp

from isreplay.api import exact_for_env
from isreplay.cli import main
from isreplay.data import Trial, TrialBatch
from isreplay.estimators import MixtureEstimator, ReplayData
from isreplay.intervals import (
    IntervalInputs,
    confidence_intervals,
    empirical_bernstein_lower,
    hcope_bounds,
    jackknife_estimates,
    resample_counts,
    resampled_log_density,
    safety_test,
    split_for_safety,
    studentized_interval,
    subset_data,
    weighted_estimates,
)
from isreplay.multi import Bound
from isreplay.policies import TabularPolicy
from isreplay.store import Store

LR = "isreplay/LeftRight-v0"


def run(capsys, *args):
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in args])
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


def tab(p0, p1):
    return TabularPolicy([[p0, 1 - p0], [p1, 1 - p1]])


def small_data(seed=0, n=24):
    """Random trials from three behaviour policies, one of them used twice as often."""
    rng = np.random.default_rng(seed)
    pols = [tab(0.3, 0.7), tab(0.5, 0.5), tab(0.2, 0.9)]
    which = rng.choice(3, size=n, p=[0.5, 0.25, 0.25])
    trials = []
    for j in which:
        t = int(rng.integers(3, 9))
        obs = rng.integers(0, 2, t)
        p_left = pols[j].probs[obs, 0]
        act = (rng.random(t) >= p_left).astype(int)
        trials.append(Trial(obs, act, (rng.random((t, 1)) < 0.4).astype(float)))
    batch = TrialBatch.from_trials(trials, 2, 2)
    return ReplayData(batch, pols, which), pols, trials


def loop_log_density(trials, pols, which, idx):
    """log p̄(hⁱ) of the resample ``idx``, by a plain loop over steps and policies."""
    counts = np.bincount(np.asarray(which)[idx], minlength=len(pols))
    out = {}
    for i in set(idx.tolist()):
        t = trials[i]
        terms = []
        for j, p in enumerate(pols):
            if counts[j]:
                ll = sum(math.log(p.probs[x, a]) for x, a in zip(t.observations, t.actions))
                terms.append(ll + math.log(counts[j]))
        out[i] = logsumexp(terms) - math.log(len(idx))
    return out


def test_resampled_denominators_equal_direct_recomputation():
    data, pols, trials = small_data()
    inputs = IntervalInputs.from_data(data)
    rng = np.random.default_rng(1)
    counts = resample_counts(data.n_trials, 6, rng)
    counts[-1] = resample_counts(data.n_trials, 1, rng, m=9)[0]  # an m-out-of-n resample (9 of 24 trials)
    assert counts[:-1].sum(axis=1).tolist() == [24] * 5 and counts[-1].sum() == 9
    fast = resampled_log_density(inputs.log_lik, inputs.policy_of, counts)
    for b in range(len(counts)):
        idx = np.repeat(np.arange(data.n_trials), counts[b].astype(int))
        # the library's own mixture on the resampled data, and a plain loop
        sub = ReplayData(data.batch.subset(idx), pols, data.policy_index[idx])
        np.testing.assert_allclose(fast[b, idx], sub.log_density, rtol=0, atol=1e-12)
        for i, v in loop_log_density(trials, pols, data.policy_index, idx).items():
            assert fast[b, i] == pytest.approx(v, abs=1e-12)
    # the full data (all counts 1) gives the stored denominators, which a resample changes
    np.testing.assert_allclose(inputs.log_density(np.ones((1, data.n_trials)))[0], data.log_density, atol=1e-12)
    assert np.abs(fast - data.log_density[None, :]).max() > 1e-3


def test_resampled_estimates_and_jackknife_equal_the_estimator_on_the_resampled_data():
    data, pols, _ = small_data(seed=3, n=30)
    target = tab(0.35, 0.8)
    inputs = IntervalInputs.from_data(data)
    lt = target.log_likelihood(data.batch)
    counts = resample_counts(data.n_trials, 4, np.random.default_rng(2))
    for normalized in (True, False):
        stats = weighted_estimates(lt, inputs.log_density(counts), counts, inputs.returns, normalized)
        for b in range(len(counts)):
            idx = np.repeat(np.arange(data.n_trials), counts[b].astype(int))
            est = MixtureEstimator(normalized=normalized).estimate(
                target, ReplayData(data.batch.subset(idx), pols, data.policy_index[idx]))
            assert stats.values[b, 0] == pytest.approx(est.value(), rel=1e-10)
            assert stats.stderr[b, 0] == pytest.approx(est.sources["reward"].stderr, rel=1e-9)
        jack = jackknife_estimates(inputs.log_lik, inputs.policy_of, lt, inputs.returns, normalized)
        for i in (0, 7, 29):
            keep = np.delete(np.arange(data.n_trials), i)
            est = MixtureEstimator(normalized=normalized).estimate(
                target, ReplayData(data.batch.subset(keep), pols, data.policy_index[keep]))
            assert jack[i, 0] == pytest.approx(est.value(), rel=1e-10)


def test_studentized_interval_is_the_bootstrap_t_formula():
    theta, se = np.array([10.0]), np.array([2.0])
    boot = np.array([[9.0], [10.0], [11.0], [14.0]])
    boot_se = np.array([[1.0], [1.0], [1.0], [1.0]])
    lo, hi = studentized_interval(theta, se, boot, boot_se, alpha=0.5)  # t* = -1, 0, 1, 4: quartiles -1 and 1
    assert (lo[0], hi[0]) == (10.0 - 1.0 * 2.0, 10.0 + 1.0 * 2.0)


def test_empirical_bernstein_bound_is_maurer_pontil_theorem_4():
    y = np.array([0.0, 0.5, 1.0, 0.25, 0.75])
    d = 0.1
    want = y.mean() - 7 * 1.0 * math.log(2 / d) / (3 * 4) - math.sqrt(2 * math.log(2 / d) * y.var(ddof=1) / 5)
    assert empirical_bernstein_lower(y, 1.0, d) == pytest.approx(want, rel=1e-12)


@pytest.fixture(scope="module")
def lr_store(tmp_path_factory):
    """Left-right, 150 trials from each of (0.3, 0.7), (0.5, 0.5), (0.2, 0.9)."""
    root = tmp_path_factory.mktemp("lr")
    store = root / "store"
    for i, (p0, p1) in enumerate(((0.3, 0.7), (0.5, 0.5), (0.2, 0.9))):
        pol = root / f"b{i}.json"
        pol.write_text(json.dumps({"class": "tabular", "probs": [[p0, 1 - p0], [p1, 1 - p1]]}))
        with pytest.raises(SystemExit) as exc:
            main(["simulate", LR, "--policy", str(pol), "--trials", "150", "--store", str(store), "--seed", str(i)])
        assert exc.value.code == 0
    return store


def policy_file(tmp_path, p0, p1, name="target.json"):
    path = tmp_path / name
    path.write_text(json.dumps({"class": "tabular", "probs": [[p0, 1 - p0], [p1, 1 - p1]]}))
    return path


def test_estimate_ci_json_gives_every_source_an_interval(tmp_path, capsys):
    store = tmp_path / "coop"
    for i in range(2):
        pol = tmp_path / f"b{i}.json"
        probs = np.full((7, 3), 1 / 3) if i == 0 else np.tile([0.5, 0.3, 0.2], (7, 1))
        pol.write_text(json.dumps({"class": "tabular", "probs": probs.tolist()}))
        assert run(capsys, "simulate", "isreplay/Cooperate-v0", "--policy", pol, "--trials", "60", "--store", store,
                   "--seed", i)[0] == 0
    target = tmp_path / "t.json"
    target.write_text(json.dumps({"class": "tabular", "probs": np.tile([0.4, 0.35, 0.25], (7, 1)).tolist()}))
    code, out, _ = run(capsys, "estimate", store, "--target", target, "--ci", "0.95", "--json")
    assert code == 0
    d = json.loads(out)
    assert len(d["sources"]) == 2
    for s in d["sources"].values():
        assert s["ci_method"] == "m-out-of-n"
        assert s["ci_low"] < s["value"] < s["ci_high"]
    assert d["ci"]["level"] == 0.95 and d["ci"]["return_range"] == [0.0, 80.0]  # reward_space [0, 4] x T = 20
    code, out, _ = run(capsys, "estimate", store, "--target", target)  # without --ci: no interval fields
    assert "ci_low" not in out
    code, out, _ = run(capsys, "estimate", store, "--target", target, "--ci", "0.9", "--ci-method", "hcope", "--json")
    for s in json.loads(out)["sources"].values():
        assert s["ci_method"] == "hcope" and s["ci_high"] is None and s["ci_low"] <= s["value"]


def test_estimate_ci_text_shows_the_interval_beside_the_value(lr_store, tmp_path, capsys):
    code, out, err = run(capsys, "estimate", lr_store, "--target", policy_file(tmp_path, 0.35, 0.8), "--ci", "0.95")
    assert code == 0
    assert "0.95 interval by m-out-of-n" in out
    line = next(l for l in out.splitlines() if l.strip().startswith("reward:"))
    lo, hi = (float(v) for v in line.split("[")[1].split("]")[0].split(","))
    value = float(line.split(":")[1].split("±")[0])
    assert lo < value < hi


def test_far_target_interval_says_it_is_unreliable(lr_store, tmp_path, capsys):
    code, out, err = run(capsys, "estimate", lr_store, "--target", policy_file(tmp_path, 0.41, 1.0), "--ci", "0.95",
                         "--json")
    d = json.loads(out)
    assert code == 0 and d["ci"]["reliable"] is False
    assert any(n.startswith("the interval is unreliable") for n in d["notes"])
    code, out, _ = run(capsys, "estimate", lr_store, "--target", policy_file(tmp_path, 0.41, 1.0), "--ci", "0.95")
    assert "(unreliable)" in out


def test_hcope_bound_is_below_the_exact_value_and_uses_the_stated_range(lr_store, tmp_path, capsys):
    target = policy_file(tmp_path, 0.35, 0.8)
    exact = exact_for_env(LR, str(target))["sources"]["reward"]["value"]
    code, out, _ = run(capsys, "estimate", lr_store, "--target", target, "--ci", "0.95", "--ci-method", "hcope",
                       "--json")
    d = json.loads(out)
    lb = d["sources"]["reward"]["ci_low"]
    assert code == 0 and 0.0 < lb < exact and d["ci"]["return_range"] == [0.0, 100.0]  # [0, 1] per step x T = 100
    assert any("assumes every return lies in [0, 100]" in n for n in d["notes"])
    # a stated range replaces the world's: a lower LOW lowers the lower bound by that shift (X = w (R - LOW))
    code, out, _ = run(capsys, "estimate", lr_store, "--target", target, "--ci", "0.95", "--ci-method", "hcope",
                       "--return-range", "-50:100", "--json")
    d2 = json.loads(out)
    assert d2["ci"]["return_range"] == [-50.0, 100.0]
    assert any("[-50, 100]" in n for n in d2["notes"])
    assert d2["sources"]["reward"]["ci_low"] < lb
    # the two-sided version holds both ends inside the range
    code, out, _ = run(capsys, "estimate", lr_store, "--target", target, "--ci", "0.95", "--ci-method", "bernstein",
                       "--json")
    s = json.loads(out)["sources"]["reward"]
    assert 0.0 <= s["ci_low"] < exact < s["ci_high"] <= 100.0


def test_hcope_bound_uses_the_range_in_the_formula():
    data, pols, _ = small_data(seed=5, n=40)
    target = tab(0.3, 0.7)  # one of the behaviour policies
    inputs = IntervalInputs.from_data(data)
    lt = target.log_likelihood(data.batch)
    lo1, _ = hcope_bounds(inputs, lt, (0.0, 10.0), 0.05, np.random.default_rng(0))
    lo2, _ = hcope_bounds(inputs, lt, (-10.0, 10.0), 0.05, np.random.default_rng(0))
    up, _ = hcope_bounds(inputs, lt, (0.0, 10.0), 0.05, np.random.default_rng(0), upper=True)
    est = MixtureEstimator(normalized=False).estimate(target, data).value()
    assert lo2[0] < lo1[0] < est < up[0]


def test_usage_errors_for_bad_levels_and_ranges(lr_store, tmp_path, capsys):
    target = policy_file(tmp_path, 0.35, 0.8)
    code, _, err = run(capsys, "estimate", lr_store, "--target", target, "--ci", "1.5")
    assert code == 2 and "between 0 and 1" in err
    code, _, err = run(capsys, "estimate", lr_store, "--target", target, "--ci", "0.9", "--return-range", "5:1")
    assert code == 2 and "LOW < HIGH" in err


def test_safety_test_finds_no_solution_when_the_data_cannot_support_the_constraint(lr_store, tmp_path, capsys):
    out = tmp_path / "best.json"
    # the optimum's return is 70.09: no policy this data can vouch for reaches 69 with 95 % confidence
    code, text, _ = run(capsys, "optimize", lr_store, "--policy-class", "tabular", "--out", out,
                        "--constraint", "reward>=69", "--confidence", "0.95")
    assert code == 0 and text.startswith("no solution found")
    assert "constraint reward>=69: lower bound" in text and "does NOT meet it" in text
    assert not out.exists()
    code, text, _ = run(capsys, "optimize", lr_store, "--policy-class", "tabular", "--out", out,
                        "--constraint", "reward>=69", "--confidence", "0.95", "--json")
    d = json.loads(text)
    assert code == 0 and d["solution"] is None and d["safety_test"]["passed"] is False
    (b,) = d["safety_test"]["bounds"]
    assert b["constraint"] == "reward>=69" and b["bound"] < 69 and not b["met"]
    assert not out.exists()


def test_safety_test_returns_a_policy_whose_held_out_bound_meets_the_constraint(lr_store, tmp_path, capsys):
    out = tmp_path / "best.json"
    code, text, _ = run(capsys, "optimize", lr_store, "--policy-class", "tabular", "--out", out,
                        "--constraint", "reward>=20", "--confidence", "0.95", "--json")
    d = json.loads(text)
    assert code == 0 and d["safety_test"]["passed"] is True and d["solution"] is not None
    assert out.exists() and json.loads(out.read_text()) == d["solution"]
    (b,) = d["safety_test"]["bounds"]
    assert b["met"] and b["bound"] >= 20
    # recompute the held-out bound independently: the same split, the same HCOPE bound
    data = Store.open(lr_store).load()
    _, safe_idx = split_for_safety(data.n_trials, np.random.default_rng(0))
    assert d["safety_test"]["n_safety_trials"] == len(safe_idx)
    policy = TabularPolicy(d["solution"]["probs"])
    tests, _ = safety_test(policy, subset_data(data, safe_idx), [Bound.parse("reward>=20")], ("reward",), 0.95,
                           return_range=(0.0, 100.0))
    assert tests[0]["bound"] == pytest.approx(b["bound"], rel=1e-12) and tests[0]["bound"] >= 20
    # and the bound holds: the policy's exact return is above it
    p = tmp_path / "sol.json"
    p.write_text(json.dumps(d["solution"]))
    assert exact_for_env(LR, str(p))["sources"]["reward"]["value"] >= b["bound"]


def test_confidence_intervals_library_call_matches_cli_default(lr_store, tmp_path):
    data = Store.open(lr_store).load()
    iv = confidence_intervals(tab(0.4, 0.7), data, level=0.95)
    est = MixtureEstimator().estimate(tab(0.4, 0.7), data)
    assert iv.method == "m-out-of-n" and iv.low[0] < est.value() < iv.high[0]


def test_resampled_denominators_keep_propensity_trials_per_trial_weights():
    data, pols, trials = small_data(seed=8, n=20)
    logged = np.full(data.n_trials, np.nan)
    prop = np.arange(data.n_trials) % 4 == 0  # every fourth trial: known only by its logged log-probability
    for i in np.flatnonzero(prop):
        t = trials[i]
        logged[i] = sum(math.log(pols[data.policy_index[i]].probs[x, a]) for x, a in zip(t.observations, t.actions))
    index = np.where(prop, 3, data.policy_index)
    mixed = ReplayData(data.batch, pols + [None], index, logged_logp=logged)
    inputs = IntervalInputs.from_data(mixed)
    counts = resample_counts(mixed.n_trials, 4, np.random.default_rng(4))
    fast = resampled_log_density(inputs.log_lik, inputs.policy_of, counts, inputs.fixed)
    for b in range(len(counts)):
        idx = np.repeat(np.arange(mixed.n_trials), counts[b].astype(int))
        sub = ReplayData(mixed.batch.subset(idx), mixed.policies, index[idx], logged_logp=logged[idx])
        np.testing.assert_allclose(fast[b, idx], sub.log_density, rtol=0, atol=1e-12)
