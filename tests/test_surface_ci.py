"""Confidence intervals on surfaces and frontiers (issue 14: ``surface --ci``, ``frontier --ci``).

A grid point's interval is the one ``estimate --ci`` gives at that policy (same method,
seed, resamples and default return range), marked unreliable where the estimate's
low-ESS rules or the weights' Pareto tail say so; HCOPE's lower bound lies below the
exact return at every grid point; a frontier point's interval is its policy's
``estimate --ci`` interval, or, for a joint mixture under eq. 2.2, the interval of the
componentwise estimate Σₖ αₖ R̂(θₖ) it shows (thesis §4.2.1), whose resampled
statistic and standard error equal a plain loop.
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from isreplay import api, plots
from isreplay.cli import main
from isreplay.estimators import MixtureEstimator
from isreplay.frontier import componentwise_interval, componentwise_stats, point_interval
from isreplay.intervals import (
    IntervalInputs,
    confidence_intervals,
    resample_counts,
    weighted_estimates,
)
from isreplay.policies import MixturePolicy, TabularPolicy, policy_from_spec
from isreplay.store import Store
from isreplay.surface import grid_policies, parse_vary

LR = "isreplay/LeftRight-v0"


def run(capsys, *args):
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in args])
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


def tab(p0, p1):
    return TabularPolicy([[p0, 1 - p0], [p1, 1 - p1]])


@pytest.fixture(scope="module")
def lr_store(tmp_path_factory):
    """Left-right (T = 100), 40 trials from each of (0.3, 0.7), (0.5, 0.5), (0.2, 0.9)."""
    store = tmp_path_factory.mktemp("lr") / "store"
    for i, (p0, p1) in enumerate([(0.3, 0.7), (0.5, 0.5), (0.2, 0.9)]):
        api.simulate_to_store(LR, tab(p0, p1), 40, store, seed=100 * i)
    return store


@pytest.fixture(scope="module")
def coop_store(tmp_path_factory):
    store = tmp_path_factory.mktemp("coop") / "store"
    api.simulate_to_store("isreplay/Cooperate-v0", TabularPolicy.uniform(7, 3), 30, store, seed=0)
    api.simulate_to_store("isreplay/Cooperate-v0", TabularPolicy.random(7, 3, np.random.default_rng(1)), 30, store,
                          seed=100)
    return store


VARY = "probs[1][0]=0.3:1:8"


def target_file(tmp_path, policy, name="t.json"):
    path = tmp_path / name
    path.write_text(json.dumps(policy.to_spec()))
    return path


# ---------------------------------------------------------------- surface --ci
@pytest.mark.parametrize("method", ["bootstrap", "hcope", "bca"])
def test_surface_interval_at_a_grid_point_is_the_estimate_interval(lr_store, tmp_path, capsys, method):
    """Every grid point's ci_low/ci_high (JSON) equal `estimate --ci` at that point's policy,
    and its reliability mark equals estimate's `ci.reliable`."""
    template = tab(0.3, 0.8)
    tfile = target_file(tmp_path, template)
    code, out, _ = run(capsys, "surface", lr_store, "--target", tfile, "--vary", VARY, "--out", tmp_path / "s.png",
                       "--ci", "0.9", "--ci-method", method, "--ci-resamples", "400" if method == "bca" else "2000",
                       "--json")
    assert code == 0
    d = json.loads(out)
    src = d["sources"]["reward"]
    policies = grid_policies(template, [parse_vary(VARY, template)])
    checked = 0
    for j in (0, 3, 7):
        pfile = target_file(tmp_path, policies[j], f"p{j}.json")
        extra = ["--ci-method", method] if method != "bootstrap" else []
        code, out, _ = run(capsys, "estimate", lr_store, "--target", pfile, "--ci", "0.9", "--json", *extra)
        if method == "bca":  # estimate --ci has no resample option: compare with the library at 400
            data = Store.open(lr_store).load()
            iv = confidence_intervals(policies[j], data, level=0.9, method="bca", return_range=(0.0, 100.0),
                                      estimate=MixtureEstimator().estimate(policies[j], data), n_resamples=400)
            want_low, want_high, want_rel = iv.low[0], iv.high[0], iv.reliable
        else:
            e = json.loads(out)
            want_low, want_high = e["sources"]["reward"]["ci_low"], e["sources"]["reward"]["ci_high"]
            want_rel = e["ci"]["reliable"]
            assert src["value"][j] == pytest.approx(e["sources"]["reward"]["value"], rel=1e-12)
        assert src["ci_low"][j] == pytest.approx(want_low, rel=1e-9)
        if want_high is None:
            assert src["ci_high"][j] is None
        else:
            assert src["ci_high"][j] == pytest.approx(want_high, rel=1e-9)
        assert d["ci"]["reliable"][j] is want_rel
        checked += 1
    assert checked == 3
    assert d["ci"]["method"] == {"bootstrap": "m-out-of-n"}.get(method, method) and d["ci"]["seed"] == 0
    assert d["ci"]["return_range"] == [[0.0, 100.0]]  # the world's reward_space [0, 1] x T = 100, as estimate


def test_surface_hcope_lower_bound_is_below_the_exact_return_everywhere(lr_store, tmp_path, capsys):
    code, out, _ = run(capsys, "surface", lr_store, "--target", target_file(tmp_path, tab(0.3, 0.8)), "--vary",
                       "probs[0][0]=0:1:11", "--exact", "--out", tmp_path / "s.png", "--ci", "0.95", "--ci-method",
                       "hcope", "--json")
    assert code == 0
    d = json.loads(out)
    low, exact = d["sources"]["reward"]["ci_low"], d["exact"]["reward"]
    assert all(h is None for h in d["sources"]["reward"]["ci_high"])
    assert all(lo <= ex for lo, ex in zip(low, exact))
    assert max(lo for lo in low) > 0.0  # the bound says something somewhere, so the test can fail


def test_surface_marks_far_points_unreliable_and_json_csv_text_carry_the_intervals(lr_store, tmp_path, capsys):
    """Near the data ((0.3, 0.7), a behaviour policy) the interval is reliable; at
    P(left | obs 1) = 1, far from every behaviour policy, it is not."""
    tfile = target_file(tmp_path, tab(0.3, 0.8))
    csv_path = tmp_path / "grid.csv"
    code, out, _ = run(capsys, "surface", lr_store, "--target", tfile, "--vary", "probs[1][0]=0.7:1:4", "--out",
                       tmp_path / "s.png", "--ci", "0.95", "--ci-resamples", "500", "--csv", csv_path, "--json")
    assert code == 0
    d = json.loads(out)
    rel = d["ci"]["reliable"]
    assert rel[0] is True and rel[-1] is False
    assert d["ci"]["n_unreliable"] == sum(r is False for r in rel) and d["ci"]["resamples"] == 500
    assert any("grid points have an unreliable interval" in n for n in d["ci"]["notes"])
    with csv_path.open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4 and {"reward_ci_low", "reward_ci_high", "ci_reliable"} <= set(rows[0])
    assert float(rows[0]["reward_ci_low"]) == pytest.approx(d["sources"]["reward"]["ci_low"][0], rel=1e-12)
    assert [r["ci_reliable"] for r in rows] == [str(r) for r in rel]
    code, out, err = run(capsys, "surface", lr_store, "--target", tfile, "--vary", "probs[1][0]=0.7:1:4", "--out",
                         tmp_path / "s.png", "--ci", "0.95", "--ci-resamples", "500")
    assert code == 0 and "0.95 intervals by m-out-of-n" in out
    assert f"intervals unreliable at {d['ci']['n_unreliable']} of 4 grid points" in out
    line = next(l for l in out.splitlines() if "largest estimate" in l)
    assert "[" in line and "]" in line
    code, out, _ = run(capsys, "surface", lr_store, "--target", tfile, "--vary", "probs[1][0]=0.7:1:4", "--out",
                       tmp_path / "s.png", "--json")
    assert "ci_low" not in out and '"ci"' not in out


def test_surface_plot_shades_the_band_and_hatches_unreliable_points(lr_store, tmp_path, monkeypatch):
    figs = []
    monkeypatch.setattr(plots, "_save", lambda fig, path: figs.append(fig) or path)
    result = api.surface_from_store(lr_store, tab(0.3, 0.8), ["probs[1][0]=0.7:1:4"], out=tmp_path / "s.png",
                                    ci=0.95, ci_resamples=200)
    assert (result.ci_reliable == 0).any() and (result.ci_reliable == 1).any()
    ax = figs[0].axes[0]
    hatched = [c for c in ax.collections if c.get_hatch()]
    solid = [c for c in ax.collections if not c.get_hatch() and len(c.get_paths()) and len(c.get_paths()[0].vertices) > 2]
    assert hatched and solid
    labels = ax.get_legend_handles_labels()[1]
    assert "0.95 interval (m-out-of-n)" in labels and any(l.startswith("interval unreliable") for l in labels)
    # the solid band spans exactly the reliable points' interval ends
    ok = result.ci_reliable == 1
    ys = np.concatenate([p.vertices[:, 1] for c in solid for p in c.get_paths()])
    assert ys.min() == pytest.approx(result.ci_low["reward"][ok].min())
    assert ys.max() == pytest.approx(result.ci_high["reward"][ok].max())
    figs.clear()
    api.surface_from_store(lr_store, tab(0.3, 0.8), ["probs[1][0]=0.7:1:4"], out=tmp_path / "s.png")
    assert not [c for c in figs[0].axes[0].collections if c.get_hatch()]  # without --ci: the ±1 s.e. band only


def test_surface_ci_usage_errors(lr_store, tmp_path, capsys):
    tfile = target_file(tmp_path, tab(0.3, 0.8))
    code, _, err = run(capsys, "surface", lr_store, "--target", tfile, "--vary", VARY, "--out", tmp_path / "s.png",
                       "--ci", "1.5")
    assert code == 2 and "between 0 and 1" in err
    code, _, err = run(capsys, "surface", lr_store, "--target", tfile, "--vary", VARY, "--out", tmp_path / "s.png",
                       "--ci", "0.9", "--return-range", "5:1")
    assert code == 2 and "LOW < HIGH" in err


# ---------------------------------------------------------------- componentwise intervals
def test_componentwise_stats_of_one_component_equal_weighted_estimates(lr_store):
    data = Store.open(lr_store).load()
    inputs = IntervalInputs.from_data(data)
    lt = np.asarray(tab(0.35, 0.8).log_likelihood(data.batch), float)
    counts = resample_counts(inputs.n, 50, np.random.default_rng(3))
    ld = inputs.log_density(counts)
    got = componentwise_stats(lt[None, :], [1.0], ld, counts, inputs.returns)
    want = weighted_estimates(lt, ld, counts, inputs.returns, True)
    np.testing.assert_allclose(got.values, want.values, rtol=1e-12)
    np.testing.assert_allclose(got.stderr, want.stderr, rtol=1e-9)
    np.testing.assert_allclose(got.ess, want.ess, rtol=1e-12)


def test_componentwise_stats_equal_a_plain_loop(coop_store):
    """Σₖ αₖ R̂(θₖ) and se² = Σᵢ cᵢ (Σₖ αₖ w̃ᵢₖ (Rⁱ − R̂ₖ))², trial by trial, on resampled counts."""
    data = Store.open(coop_store).load()
    inputs = IntervalInputs.from_data(data)
    rng = np.random.default_rng(5)
    comps = [TabularPolicy.random(7, 3, rng) for _ in range(3)]
    alphas = np.array([0.2, 0.5, 0.3])
    lts = np.stack([c.log_likelihood(data.batch) for c in comps])
    counts = resample_counts(inputs.n, 4, rng)
    ld = inputs.log_density(counts)
    got = componentwise_stats(lts, alphas, ld, counts, inputs.returns)
    for b in range(4):
        vals, phi = np.zeros(2), np.zeros((inputs.n, 2))
        for k in range(3):
            w = [counts[b, i] * np.exp(lts[k, i] - ld[b, i]) for i in range(inputs.n)]
            total = sum(w)
            v = sum(w[i] * inputs.returns[i] for i in range(inputs.n)) / total
            vals += alphas[k] * v
            for i in range(inputs.n):
                if counts[b, i]:
                    phi[i] += alphas[k] * (w[i] / counts[b, i] / total) * (inputs.returns[i] - v)
        se = np.sqrt(sum(counts[b, i] * phi[i] ** 2 for i in range(inputs.n)))
        np.testing.assert_allclose(got.values[b], vals, rtol=1e-10)
        np.testing.assert_allclose(got.stderr[b], se, rtol=1e-9)


@pytest.mark.parametrize("method", ["m-out-of-n", "percentile", "studentized", "bca", "normal"])
def test_componentwise_interval_with_one_live_component_is_that_components_interval(lr_store, method):
    data = Store.open(lr_store).load()
    a, b = tab(0.35, 0.8), tab(0.25, 0.6)
    iv = componentwise_interval(MixturePolicy([a, b], [1.0, 0.0]), data, level=0.9, method=method,
                                return_range=(0, 100), n_resamples=500)
    ref = confidence_intervals(a, data, level=0.9, method=method, return_range=(0, 100), n_resamples=500,
                               estimate=MixtureEstimator().estimate(a, data))
    np.testing.assert_allclose(iv.low, ref.low, rtol=1e-9)
    np.testing.assert_allclose(iv.high, ref.high, rtol=1e-9)
    assert iv.reliable == ref.reliable and iv.method == ref.method


def test_componentwise_interval_is_centred_on_the_componentwise_estimate(lr_store):
    data = Store.open(lr_store).load()
    a, b = tab(0.35, 0.8), tab(0.5, 0.5)
    mix = MixturePolicy([a, b], [0.5, 0.5])
    theta = 0.5 * MixtureEstimator().estimate(a, data).value() + 0.5 * MixtureEstimator().estimate(b, data).value()
    direct = MixtureEstimator().estimate(mix, data).value()
    iv = componentwise_interval(mix, data, level=0.95, method="normal")
    half = (iv.high[0] - iv.low[0]) / 2
    assert (iv.low[0] + iv.high[0]) / 2 == pytest.approx(theta, rel=1e-12) and half > 0
    assert abs(direct - theta) > 1e-6  # the mixture-as-one-policy estimate is another number
    d = point_interval(mix, data, level=0.95, method="normal", componentwise=True)
    assert d["sources"]["reward"]["ci_low"] == pytest.approx(iv.low[0], rel=1e-12)


# ---------------------------------------------------------------- frontier --ci
def test_frontier_constraint_sweep_points_carry_their_policies_estimate_interval(coop_store, tmp_path, capsys):
    code, out, _ = run(capsys, "frontier", coop_store, "--policy-class", "tabular", "--sweep-constraint",
                       "source2>=6:12:2", "--maximize", "source1", "--out", tmp_path / "f.png", "--ci", "0.9",
                       "--json")
    assert code == 0
    d = json.loads(out)
    for k, p in enumerate(d["points"]):
        assert p["ci"]["level"] == 0.9 and p["ci"]["method"] == "m-out-of-n"
        pfile = tmp_path / f"p{k}.json"
        pfile.write_text(json.dumps(p["policy"]))
        code, est_out, _ = run(capsys, "estimate", coop_store, "--target", pfile, "--ci", "0.9", "--json")
        e = json.loads(est_out)
        for s in ("source1", "source2"):
            for end in ("ci_low", "ci_high"):
                want, got = e["sources"][s][end], p["ci"]["sources"][s][end]
                assert (got is None and want is None) or got == pytest.approx(want, rel=1e-9)
        assert p["ci"]["reliable"] is e["ci"]["reliable"]


def test_frontier_joint_sweep_intervals_text_json_and_error_bars(coop_store, tmp_path, capsys, monkeypatch):
    figs = []
    monkeypatch.setattr(plots, "_save", lambda fig, path: figs.append(fig) or path)
    code, out, _ = run(capsys, "frontier", coop_store, "--policy-class", "tabular", "--sweep-weights", "3",
                       "--out", tmp_path / "f.png", "--ci", "0.95", "--ci-method", "normal", "--json")
    assert code == 0
    d = json.loads(out)
    data = Store.open(coop_store).load()
    for p in d["points"]:
        mix = policy_from_spec(p["policy"])
        iv = componentwise_interval(mix, data, level=0.95, method="normal", return_range=[(0.0, 80.0)] * 2)
        for k, s in enumerate(("source1", "source2")):
            assert p["ci"]["sources"][s]["ci_low"] == pytest.approx(iv.low[k], rel=1e-9)
            assert p["ci"]["sources"][s]["ci_low"] <= p["estimate"][s] <= p["ci"]["sources"][s]["ci_high"]
    ax = figs[-1].axes[0]
    assert ax.containers and len(ax.containers[0].lines[2]) == 2  # x and y error bars
    code, out, _ = run(capsys, "frontier", coop_store, "--policy-class", "tabular", "--sweep-weights", "3",
                       "--out", tmp_path / "f.png", "--ci", "0.95", "--ci-method", "normal")
    assert code == 0 and "interval source1" in out and "0.95 intervals by normal" in out
    row = next(l for l in out.splitlines() if l.startswith("weights [0.5, 0.5]"))
    assert row.count("[") == 3  # the label's weights and one interval per source
    code, out, _ = run(capsys, "frontier", coop_store, "--policy-class", "tabular", "--sweep-weights", "3",
                       "--out", tmp_path / "f.png", "--json")
    assert all("ci" not in p for p in json.loads(out)["points"])
