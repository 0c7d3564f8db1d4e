"""The market-maker worlds of thesis chapter 5 (shared/worlds.md, basic and spread models).

The dynamics against a plain loop written here from the text of shared/worlds.md (fed
the environment's own uniforms), the exact Markov-chain evaluation
(``isreplay.worlds.market_exact``) against a brute-force sum over every history of a
short day and against long simulations (the must-show: threshold policies' exact
profits within the simulation's standard error, and threshold 1's per-step stationary
limit equal to the closed form of shared/worlds.md), the truncation bound, the
spread model's reflex (fig 5.7), and ``isreplay exact`` on the market world.
"""

from __future__ import annotations

import json
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.utils.seeding import np_random

from isreplay.cli import main
from isreplay.errors import PolicyError, WorldError
from isreplay.policies import BoltzmannPolicy, FSCPolicy, MixturePolicy, TabularPolicy, get_feature_map
from isreplay.simulate import run_trial
from isreplay.worlds import WORLDS, default_features, make_env, reward_sources
from isreplay.worlds.market import (
    SPREAD_TABLE,
    controller_chooser,
    episode_trace,
    event_probabilities,
    hold_policy,
    market_rollout,
    spread_requote,
    threshold_policy,
)
from isreplay.worlds.market_exact import (
    market_chain,
    market_exact,
    stationary_profit_per_step,
    threshold_one_closed_form,
)

MARKET, SPREAD = "isreplay/Market-v0", "isreplay/MarketSpread-v0"


# ---------------------------------------------------------------- a plain loop from shared/worlds.md
def plain_event(u: float, noise: float) -> str:
    """One event from a uniform, in the order up, down, uninformed buy, uninformed sell, informed."""
    lp = 1 / (7 + 10 * noise)
    li, lu = 5 * lp, noise * 5 * lp
    edges = np.cumsum([lp, lp, lu, lu, li])
    return ("up", "down", "ubuy", "usell", "informed")[min(int(np.searchsorted(edges, u, side="right")), 4)]


def plain_day(policy_action, uniforms, noise: float, horizon: int) -> list[dict]:
    """The basic model, written from the text: one event per step, then the quote move."""
    true, quote, cash, inv, imb = 100, 100, 0, 0, 0
    rows = []
    for t in range(horizon):
        e = plain_event(uniforms[t], noise)
        order = "none"
        if e == "up":
            true += 1
        elif e == "down":
            true -= 1
        elif e == "ubuy" or (e == "informed" and true > quote):
            order = "buy"
        elif e == "usell" or (e == "informed" and true < quote):
            order = "sell"
        if order == "buy":
            cash, inv, imb = cash + quote, inv - 1, imb + 1
        elif order == "sell":
            cash, inv, imb = cash - quote, inv + 1, imb - 1
        a = policy_action(max(-3, min(3, imb)) + 3)
        rows.append({"true_price": true, "quote": quote, "cash": cash, "inventory": inv, "imbalance": imb,
                     "order": order})
        if a != 1:
            quote, imb = quote + a - 1, 0
    rows.append({"profit": cash + inv * true})
    return rows


def env_uniforms(seed: int, n: int) -> np.ndarray:
    g, _ = np_random(seed)
    return g.random(n)


# ---------------------------------------------------------------- the worlds
@pytest.mark.parametrize("env_id", [MARKET, SPREAD])
def test_registered_and_checked(env_id):
    assert env_id in WORLDS
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(gymnasium.make(env_id).unwrapped)


def test_spaces_sources_and_kwargs():
    env = make_env(MARKET, {"noise": 0.5})
    assert env.observation_space.n == 7 and env.action_space.n == 3
    assert reward_sources(env) == ("profit",) and default_features(env) == "market"
    orders = make_env(MARKET, {"noise": 0.5, "observation": "orders"})
    assert orders.observation_space.n == 3 and default_features(orders) is None
    spread = make_env(SPREAD)
    assert spread.observation_space.n == 5 and reward_sources(spread) == ("profit", "spread")
    with pytest.raises(WorldError, match="noise"):
        make_env(MARKET, {"noise": -0.1})
    with pytest.raises(WorldError, match="observation"):
        make_env(MARKET, {"observation": "prices"})


def test_event_probabilities_follow_the_text():
    for noise in (0.0, 0.3, 1.5):
        lp, lp2, lu, lu2, li = event_probabilities(noise)
        assert lp == lp2 and lu == lu2 and abs(2 * lp + 2 * lu + li - 1) < 1e-15
        assert li == pytest.approx(5 * lp) and lu == pytest.approx(noise * li)
        assert lp == pytest.approx(1 / (7 + 10 * noise))


@pytest.mark.parametrize("seed,noise", [(0, 0.2), (5, 1.0), (11, 0.0)])
def test_env_steps_equal_a_plain_loop(seed, noise):
    """Fed the env's own uniforms (one at reset, one per later step), the plain loop from
    the text gives the same prices, trades, imbalance and profit, paid only at the last step."""
    horizon = 30
    table = threshold_policy(1).probs
    act = lambda x: int(table[x].argmax())  # noqa: E731
    rows = plain_day(act, env_uniforms(seed, horizon), noise, horizon)
    env = make_env(MARKET, {"noise": noise, "horizon": horizon})
    obs, info = env.reset(seed=seed)
    order_name = {0: "sell", 1: "none", 2: "buy"}
    for t in range(horizon):
        r = rows[t]
        assert (info["true_price"], info["quote"], info["cash"], info["inventory"], info["imbalance"]) == \
            (r["true_price"], r["quote"], r["cash"], r["inventory"], r["imbalance"]), t
        assert order_name[info["order"]] == r["order"]
        assert obs == max(-3, min(3, r["imbalance"])) + 3
        obs, reward, terminated, truncated, info = env.step(act(obs))
        assert not terminated and truncated == (t == horizon - 1)
        assert reward.shape == (1,) and reward[0] == (rows[-1]["profit"] if t == horizon - 1 else 0.0)


def test_net_worth_changes_sum_to_the_profit():
    env = make_env(MARKET, {"noise": 0.4})
    rng = np.random.default_rng(0)
    policy = TabularPolicy(rng.dirichlet(np.ones(3), size=7))
    obs, info = env.reset(seed=3)
    worth, profit, done = [info["net_worth"]], 0.0, False
    assert info["net_worth"] == 0  # the first event trades at p = p*
    while not done:
        obs, reward, _, done, info = env.step(policy.act(None, obs, rng)[0])
        worth.append(info["net_worth"])
        profit += reward[0]
    assert profit == worth[-1] == info["cash"] + info["inventory"] * info["true_price"]


def test_seeded_determinism():
    env = make_env(MARKET, {"noise": 0.3})
    a = run_trial(env, threshold_policy(2), np.random.default_rng(0), seed=9)
    b = run_trial(env, threshold_policy(2), np.random.default_rng(0), seed=9)
    assert np.array_equal(a.observations, b.observations) and np.array_equal(a.returns, b.returns)


# ---------------------------------------------------------------- exact evaluation
def brute_force(controller, noise: float, horizon: int, observation: str = "imbalance") -> tuple[float, float]:
    """E[profit] and E[profit²] by summing over every history (events, actions, memory)."""
    pa, pm, m0 = controller.action_probs, controller.memory_probs, controller.initial_memory
    probs = event_probabilities(noise)
    m1 = m2 = 0.0

    def go(t, prob, true, quote, cash, inv, imb, m):
        nonlocal m1, m2
        if t == horizon:
            profit = cash + inv * true
            m1 += prob * profit
            m2 += prob * profit * profit
            return
        for e, pe in enumerate(probs):
            if pe == 0:
                continue
            tr, c, i, b, order = true, cash, inv, imb, 1
            if e == 0:
                tr += 1
            elif e == 1:
                tr -= 1
            elif e == 2 or (e == 4 and true > quote):
                c, i, b, order = cash + quote, inv - 1, imb + 1, 2
            elif e == 3 or (e == 4 and true < quote):
                c, i, b, order = cash - quote, inv + 1, imb - 1, 0
            x = max(-3, min(3, b)) + 3 if observation == "imbalance" else order
            for a in range(3):
                for m_next in range(len(m0)):
                    w = prob * pe * pa[x, m, a] * pm[x, m, m_next]
                    if w > 0:
                        go(t + 1, w, tr, quote + a - 1, c, i, 0 if a != 1 else b, m_next)

    for m in range(len(m0)):
        if m0[m] > 0:
            go(0, m0[m], 100, 100, 0, 0, 0, m)
    return m1, m2


def test_exact_equals_brute_force_reactive():
    rng = np.random.default_rng(1)
    policy = TabularPolicy(rng.dirichlet(np.ones(3), size=7))
    for noise in (0.0, 0.7):
        m1, m2 = brute_force(policy.controller(), noise, 4)
        ex = market_chain(policy, noise, 4)
        assert ex.profit == pytest.approx(m1, abs=1e-12)
        assert ex.std == pytest.approx(np.sqrt(m2 - m1 * m1), abs=1e-9)
        assert ex.per_step.sum() == pytest.approx(m1, abs=1e-12)  # eq. (1): -λi Σ E|d_t|


def test_exact_equals_brute_force_controller_on_orders():
    policy = FSCPolicy.random(3, 3, 2, np.random.default_rng(2))
    m1, m2 = brute_force(policy.controller(), 0.4, 3, observation="orders")
    ex = market_chain(policy, 0.4, 3, observation="orders")
    assert ex.profit == pytest.approx(m1, abs=1e-12)
    assert ex.std == pytest.approx(np.sqrt(m2 - m1 * m1), abs=1e-9)


def _simulate(policy, noise, n, seed, observation="imbalance"):
    rng = np.random.default_rng(seed)
    return market_rollout(controller_chooser(policy.controller(), n, rng), n, rng, noise=noise,
                          observation=observation)[:, 0]


@pytest.mark.parametrize("noise", [0.2, 1.0])
def test_must_show_threshold_profits_match_a_long_simulation(noise):
    """Issue 16 must-show: exact expected profit of thresholds 1, 2, 3 (and of hold) within
    3 standard errors of a 100,000-trial simulation; the standard deviation too (2 %)."""
    for k, policy in [(1, threshold_policy(1)), (2, threshold_policy(2)), (3, threshold_policy(3)),
                      ("hold", hold_policy())]:
        ex = market_exact(policy, noise)
        r = _simulate(policy, noise, 100_000, seed=17)
        se = r.std(ddof=1) / np.sqrt(len(r))
        assert abs(r.mean() - ex.profit) <= 3 * se, (k, ex.profit, r.mean(), se)
        assert abs(r.std(ddof=1) - ex.std) <= 0.02 * ex.std, (k, ex.std, r.std())
        assert ex.error_bound <= 1e-6


def test_must_show_threshold_one_stationary_limit_is_the_closed_form():
    """Issue 16 must-show: −2(a+u)(a+u+1)/(2a+2u+1)², a = 0.2, u = noise (−0.245 at noise 0)."""
    assert threshold_one_closed_form(0.0) == pytest.approx(-0.245, abs=5e-4)
    for noise in (0.0, 0.2, 0.7, 1.5):
        assert stationary_profit_per_step(threshold_policy(1), noise) == pytest.approx(
            threshold_one_closed_form(noise), abs=1e-9)


def test_thresholds_cross_as_noise_grows():
    low = [market_exact(threshold_policy(k), 0.0).profit for k in (1, 2, 3)]
    high = [market_exact(threshold_policy(k), 1.5).profit for k in (1, 2, 3)]
    assert low[0] > low[1] > low[2]
    assert max(high[1], high[2]) > high[0]


def test_controller_on_orders_matches_simulation():
    policy = FSCPolicy.random(3, 3, 3, np.random.default_rng(4))
    ex = market_exact(policy, 0.6, observation="orders")
    r = _simulate(policy, 0.6, 50_000, seed=3, observation="orders")
    assert abs(r.mean() - ex.profit) <= 3 * r.std(ddof=1) / np.sqrt(len(r))


def test_truncation_error_is_bounded_and_reported():
    policy = threshold_policy(3)
    full = market_exact(policy, 0.0)
    cut = market_chain(policy, 0.0, d_bound=4, imbalance_bound=3)
    assert cut.escaped > 1e-3 and abs(cut.profit - full.profit) <= cut.error_bound
    assert cut.std_bounds[0] <= full.std <= cut.std_bounds[1]
    assert full.error_bound <= 1e-6 and full.d_bound >= 32
    # a policy that walks its quote away widens the truncation until nothing escapes
    raise_always = TabularPolicy(np.tile(np.eye(3)[2], (7, 1)))
    far = market_exact(raise_always, 0.2)
    assert far.error_bound <= 1e-6 and far.d_bound > 32


def test_mixture_and_boltzmann_are_exact():
    b = BoltzmannPolicy([1.0, -4.0, -1.0, 4.0], "market", bound=10)
    t1 = threshold_policy(1)
    mix = MixturePolicy([b, t1], [0.25, 0.75])
    eb, et, em = market_exact(b, 0.3), market_exact(t1, 0.3), market_exact(mix, 0.3)
    assert em.profit == pytest.approx(0.25 * eb.profit + 0.75 * et.profit)
    r = np.concatenate([_simulate(b, 0.3, 25_000, 1), _simulate(t1, 0.3, 75_000, 2)])
    assert abs(r.std() - em.std) <= 0.02 * em.std
    with pytest.raises(PolicyError, match="observations"):
        market_exact(FSCPolicy.random(3, 3, 2, np.random.default_rng(0)), 0.3)  # orders policy, imbalance world


def test_market_features():
    fmap = get_feature_map("market")
    phi = fmap.features(np.arange(7))
    imb = np.arange(-3, 4)
    assert np.array_equal(phi[:, 0], np.stack([np.ones(7), imb, 0 * imb, 0 * imb], axis=1))  # lower
    assert not phi[:, 1].any()  # hold
    assert np.array_equal(phi[:, 2], np.stack([0 * imb, 0 * imb, np.ones(7), imb], axis=1))  # raise


def test_exact_cli(tmp_path, capsys):
    path = tmp_path / "k2.json"
    path.write_text(json.dumps(threshold_policy(2).to_spec()))
    with pytest.raises(SystemExit) as e:
        main(["exact", MARKET, "--policy", str(path), "--env-kwargs", '{"noise": 1.0}', "--json"])
    assert e.value.code in (0, None)
    out = json.loads(capsys.readouterr().out)
    assert out["sources"]["profit"]["value"] == pytest.approx(market_exact(threshold_policy(2), 1.0).profit)
    assert out["details"]["truncation_error_bound"] <= 1e-6 and out["details"]["std"] > 0
    with pytest.raises(SystemExit) as e:
        main(["exact", MARKET, "--policy", str(path), "--env-kwargs", '{"noise": 1.0}'])
    text = capsys.readouterr().out
    assert "profit: -29.738" in text and "truncation_error_bound" in text


def test_price_trace():
    env = make_env(MARKET, {"noise": 0.2})
    tr = episode_trace(env, threshold_policy(1), seed=4)
    assert len(tr["true_price"]) == len(tr["bid"]) == 100 and np.array_equal(tr["bid"], tr["ask"])
    assert tr["bid"][0] == 100 and np.all(np.abs(np.diff(tr["bid"])) <= 1)
    assert tr["profit"] == run_trial(env, threshold_policy(1), np.random.default_rng(4), seed=4).returns[0]


# ---------------------------------------------------------------- the spread model
def test_spread_table_is_fig_5_7():
    # rows narrow / keep / widen; columns imbalance -, 0, +; entries (bid, ask) changes
    assert SPREAD_TABLE.tolist() == [[[0, -1], [1, -1], [1, 0]], [[-1, -1], [0, 0], [1, 1]],
                                     [[-1, 0], [-1, 1], [0, 1]]]
    bid, ask, imb = np.array([99, 99, 99, 100, 100]), np.array([101, 101, 101, 101, 100]), np.array([0, -2, 1, 0, -1])
    b, a, i = spread_requote(bid, ask, imb, np.array([0, 2, 1, 0, 0]))
    assert b.tolist() == [100, 98, 100, 100, 100] and a.tolist() == [100, 101, 102, 101, 100]
    assert i.tolist() == [0, 0, 0, 0, -1]  # no quote changed in the last two: imbalance kept


def test_spread_world_rewards():
    env = make_env(SPREAD, {"noise": 0.2})
    obs, info = env.reset(seed=2)
    assert (info["bid"], info["ask"]) == (99, 101) and obs == 2
    spreads, total, done = [], np.zeros(2), False
    while not done:
        spreads.append(info["ask"] - info["bid"])
        obs, reward, _, done, info = env.step(1)
        total += reward
        assert reward[0] == 0 or done
        assert obs == min(info["ask"] - info["bid"], 4)
    assert total[1] == -sum(spreads) and total[0] == info["cash"] + info["inventory"] * info["true_price"]
    assert spreads == [2] * 100  # keep: the reflex moves both quotes together


def test_spread_rollout_matches_env():
    env = make_env(SPREAD, {"noise": 0.2})
    policy = TabularPolicy(np.random.default_rng(0).dirichlet(np.ones(3), size=5))
    rng = np.random.default_rng(5)
    vec = env.unwrapped.controller_returns(policy.controller(), 20_000, rng)
    steps = np.stack([run_trial(env, policy, np.random.default_rng(s), seed=s).returns for s in range(400)])
    for k in range(2):
        se = np.hypot(vec[:, k].std() / np.sqrt(len(vec)), steps[:, k].std() / np.sqrt(len(steps)))
        assert abs(vec[:, k].mean() - steps[:, k].mean()) <= 4 * se


# ---------------------------------------------------------------- Boltzmann on the market features
def test_boltzmann_counts_path_equals_the_step_by_step_likelihood():
    """The counts path of a discrete feature map (what makes fig 5.5's Boltzmann runs
    affordable) equals the per-step sums of thesis §3.2.1, likelihood and gradient."""
    from isreplay.data import TrialBatch, segment_sum
    from isreplay.policies.boltzmann import boltzmann_log_probs, boltzmann_score

    env = make_env(MARKET, {"noise": 0.3})
    p = BoltzmannPolicy([1.0, -2.0, 0.5, 3.0], "market", bound=10)
    q = BoltzmannPolicy([0.0, 1.0, -0.5, 2.0], "market", bound=10)
    batch = TrialBatch.from_trials([run_trial(env, p, np.random.default_rng(s), seed=s) for s in range(12)], 3, 7,
                                   ("profit",))
    phi = p.feature_map.features(batch.observations)
    rows = np.arange(batch.n_steps_total)
    for pol in (p, q):
        logp = boltzmann_log_probs(phi, pol.weights)
        ll = segment_sum(logp[rows, batch.actions], batch.offsets)
        grad = segment_sum(boltzmann_score(phi, batch.actions, np.exp(logp)), batch.offsets)
        ll2, grad2 = pol.log_likelihood_grad(batch)
        assert np.allclose(pol.log_likelihood(batch), ll, atol=1e-10) and np.allclose(ll2, ll, atol=1e-10)
        assert np.allclose(grad2, grad, atol=1e-10)
    many = BoltzmannPolicy.log_likelihood_many([p, q], batch)
    assert np.allclose(many, np.stack([p.log_likelihood(batch), q.log_likelihood(batch)], axis=1), atol=1e-10)


# ---------------------------------------------------------------- SARSA (thesis §5.2.3)
def test_sarsa_update_and_epsilon_greedy():
    from isreplay.baselines import epsilon_greedy, sarsa_update

    q = np.zeros((2, 3))
    sarsa_update(q, 0, 1, 2.0, 1, 2, False, 0.5, 1.0)
    assert q[0, 1] == 1.0
    q[1, 2] = 4.0
    sarsa_update(q, 0, 1, 2.0, 1, 2, False, 0.5, 1.0)
    assert q[0, 1] == 1.0 + 0.5 * (2.0 + 4.0 - 1.0)
    sarsa_update(q, 1, 2, -1.0, 0, 0, True, 1.0, 1.0)  # last step: no bootstrap
    assert q[1, 2] == -1.0
    pol = epsilon_greedy(np.array([[0.0, 1.0, 1.0], [3.0, 0.0, 0.0]]), 0.3)
    assert np.allclose(pol.probs, [[0.1, 0.45, 0.45], [0.8, 0.1, 0.1]])


def test_sarsa_net_worth_rewards_sum_to_the_profit(monkeypatch):
    """The per-step reward is the change in the true net worth; over a day it sums to the
    profit the world pays at the close."""
    import isreplay.baselines as baselines
    from isreplay.baselines import sarsa

    seen = []
    real = baselines.sarsa_update

    def spy(q, x, a, r, x2, a2, last, alpha, gamma):
        seen.append(r)
        real(q, x, a, r, x2, a2, last, alpha, gamma)

    monkeypatch.setattr(baselines, "sarsa_update", spy)
    res = sarsa(make_env(MARKET, {"noise": 0.2}), 3, seed=4)
    assert len(seen) == 300 and sum(seen) == pytest.approx(sum(float(r[0]) for r in res.returns))
    assert all(len(t.actions) == 100 for t in res.trials)


def test_sarsa_learns_a_threshold_policy():
    """At noise 0.2 the greedy table of 1,000 SARSA episodes earns, exactly, within 3 of the
    best threshold policy (k = 1, -33.84)."""
    from isreplay.baselines import greedy_policy, sarsa

    res = sarsa(make_env(MARKET, {"noise": 0.2}), 1000, alpha=0.05, alpha_decay=0.002, seed=0)
    best = market_exact(threshold_policy(1), 0.2).profit
    assert market_exact(greedy_policy(res.q), 0.2).profit >= best - 3


def test_learn_sarsa_cli(tmp_path, capsys):
    store, out = tmp_path / "s", tmp_path / "p.json"
    with pytest.raises(SystemExit) as e:
        main(["learn", MARKET, "--store", str(store), "--policy-class", "tabular", "--learner", "sarsa",
              "--trials", "12", "--seed", "3", "--out", str(out), "--json"])
    assert e.value.code in (0, None)
    d = json.loads(capsys.readouterr().out)
    assert d["n_trials"] == 12 and len(d["returns"]) == 12
    from isreplay.api import store_summary
    from isreplay.policies import load_policy

    assert store_summary(store)["n_trials"] == 12
    assert load_policy(out).probs.shape == (7, 3)
    with pytest.raises(SystemExit) as e:  # a store with trials: SARSA cannot rebuild its Q table
        main(["learn", MARKET, "--store", str(store), "--policy-class", "tabular", "--learner", "sarsa",
              "--trials", "20"])
    assert e.value.code == 1 and "starts from an empty store" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["learn", MARKET, "--store", str(tmp_path / "t"), "--policy-class", "tabular", "--learner", "sarsa",
              "--trials", "20", "--theta", "0.03"])
    assert e.value.code == 1 and "takes no --theta" in capsys.readouterr().err
    assert not (tmp_path / "t").exists()
