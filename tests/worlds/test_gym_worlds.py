"""Gymnasium's own worlds and other packages' worlds through isreplay (issues 13 and 17).

Toy-text worlds get an exact model from their table ``P`` (checked against Monte Carlo
through ``env.step``, which shares none of the model's code); worlds load from files and
from gymnasium's ``module:EnvId``; deprecated ids keep gymnasium's message; integer grids
read as one discrete observation; vector rewards are named; box observations work with
``linear`` Boltzmann features from simulation to estimation.
"""

from __future__ import annotations

import importlib.util
import json
import textwrap

import gymnasium
import numpy as np
import pytest

from isreplay import api
from isreplay.cli import main
from isreplay.errors import PolicyError, WorldError
from isreplay.evaluate import evaluate_policy, policy_returns, summarize_returns
from isreplay.exact import exact_returns
from isreplay.policies import BoltzmannPolicy, TabularPolicy
from isreplay.store import Store
from isreplay.worlds import (
    KNOWN_REWARD_SOURCES,
    WORLDS,
    ExternalMemory,
    GridObservation,
    decode_grid,
    encode_grid,
    finite_model,
    grid_info,
    make_env,
    registered_worlds,
    reward_sources,
)
from isreplay.worlds.grid import grid_of
from isreplay.worlds.toytext import model_from_table

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning", "ignore::DeprecationWarning")

#: The optimal FrozenLake-v1 (slippery 4x4) actions per cell: 0 left, 1 down, 2 right, 3 up.
FROZENLAKE_BEST = [0, 3, 3, 3, 0, 0, 0, 0, 3, 1, 0, 0, 0, 2, 1, 0]


def _soft_table(actions, n_actions=4, keep=0.85):
    probs = np.full((len(actions), n_actions), (1 - keep) / (n_actions - 1))
    probs[np.arange(len(actions)), actions] = keep
    return TabularPolicy(probs)


def summarize(returns):
    return {"sources": summarize_returns(returns, ("reward",))}


def _within(exact, result, source="reward", k=3.0):
    s = result["sources"][source]
    return abs(exact - s["value"]) <= k * s["stderr"], (exact, s["value"], s["stderr"])


# ---------------------------------------------------------------- toy-text: exact from P
@pytest.mark.parametrize("kwargs", [{}, {"is_slippery": False}], ids=["slippery", "not-slippery"])
@pytest.mark.parametrize("which", ["uniform", "table"])
def test_frozenlake_exact_matches_10000_trials(kwargs, which):
    """`exact` on FrozenLake-v1 (its table P, T = 100 from its TimeLimit) agrees with a
    10,000-trial `evaluate` within 3 standard errors (issue 13)."""
    policy = TabularPolicy.uniform(16, 4) if which == "uniform" else _soft_table(FROZENLAKE_BEST)
    exact = api.exact_for_env("FrozenLake-v1", policy, env_kwargs=kwargs)["sources"]["reward"]["value"]
    result = api.evaluate_in_env("FrozenLake-v1", policy, 10_000, seed=0, env_kwargs=kwargs)
    ok, figures = _within(exact, result)
    assert ok, figures
    assert result["sources"]["reward"]["stderr"] > 0


@pytest.mark.parametrize("which,n", [("uniform", 3000), ("table", 1000)])
def test_frozenlake_exact_matches_env_steps(which, n):
    """The same check by stepping gymnasium's own env (method="env"), which shares no code
    with the model: the termination and time-limit semantics of the model are the env's."""
    policy = TabularPolicy.uniform(16, 4) if which == "uniform" else _soft_table(FROZENLAKE_BEST)
    env = make_env("FrozenLake-v1")
    exact = exact_returns(finite_model(env), policy)[0]
    result = evaluate_policy(env, policy, n, seed=1, method="env")
    assert result["method"] == "env"
    ok, figures = _within(exact, result)
    assert ok, figures


def test_frozenlake_model_and_optimum():
    """The model has the 16 cells plus the absorbing end state; terminated transitions lead
    there, it pays nothing, and backward induction over T = 100 gives the issue's optimum
    0.744 (the stationary best policy 0.740)."""
    m = finite_model(make_env("FrozenLake-v1"))
    assert (m.n_states, m.n_actions, m.n_observations, m.horizon, m.sources) == (17, 4, 16, 100, ("reward",))
    end = 16
    np.testing.assert_array_equal(m.transitions[end, :, end], 1.0)
    assert np.all(m.rewards[end] == 0)
    # goal 15 is reached from 14 by moving right (slippery: 1/3 each of down, right, up)
    assert m.transitions[14, 2, end] == pytest.approx(1 / 3)
    assert m.rewards[14, 2, end, 0] == 1.0
    # a hole (5) and the goal are left only to the end state, with reward 0
    for s in (5, 15):
        np.testing.assert_array_equal(m.transitions[s, :, end], 1.0)
    r = np.einsum("sat,sat->sa", m.transitions, m.rewards[..., 0])
    v = np.zeros(m.n_states)
    for _ in range(m.horizon):
        q = r + m.transitions @ v
        v = q.max(axis=1)
    assert v @ m.initial == pytest.approx(0.7442, abs=1e-4)
    best = np.zeros((16, 4))
    best[np.arange(16), FROZENLAKE_BEST] = 1
    assert exact_returns(m, TabularPolicy(best))[0] == pytest.approx(0.7402, abs=1e-4)


def test_early_termination_makes_short_trials(tmp_path):
    """In the store, a trial that ends in a hole or at the goal has fewer than T steps."""
    api.simulate_to_store("FrozenLake-v1", TabularPolicy.uniform(16, 4), 50, tmp_path / "s", seed=0)
    batch = Store.open(tmp_path / "s").load().batch
    assert batch.lengths.max() <= 100 and batch.lengths.min() < 100
    assert np.all(batch.lengths < 100)  # a uniform walk always falls in a hole well before T


def _greedy_from_table(table, horizon):
    """First-step greedy actions of backward induction on a toy-text table, by plain loops
    over P (no isreplay code): Q(s, a) = Σ p (r + [not terminated] V(s'))."""
    n = len(table)
    v = np.zeros(n)
    for _ in range(horizon):
        q = np.array([[sum(p * (r + (0.0 if done else v[s2])) for p, s2, r, done in table[s][a])
                       for a in range(len(table[s]))] for s in range(n)])
        v = q.max(axis=1)
    return q.argmax(axis=1)


def test_taxi_exact_matches_env_steps():
    """Taxi-v4 ends on a drop-off into a state that is *not* absorbing in P (the episode
    ends, the table goes on). With a near-greedy policy (computed from P by plain loops)
    most trials end that way within a time limit of 20, so exact agrees with 1,000 trials
    stepped through the env only if the model stops paying at termination."""
    env = make_env("Taxi-v4", {"max_episode_steps": 20})
    m = finite_model(env)
    assert (m.n_states, m.n_actions, m.horizon) == (501, 6, 20)
    policy = _soft_table(_greedy_from_table(env.unwrapped.P, 20), 6, keep=0.97)
    exact = exact_returns(m, policy)[0]
    returns, _ = policy_returns(env, policy, 1000, seed=2, method="env")
    assert (returns > 0).mean() > 0.5  # most trials end with a drop-off
    ok, figures = _within(exact, summarize(returns))
    assert ok, figures


def test_cliffwalking_needs_a_time_limit():
    """CliffWalking-v1 has no TimeLimit: exact refuses in one line and says how to give one;
    with max_episode_steps it works and matches Monte Carlo."""
    with pytest.raises(WorldError) as err:
        finite_model(make_env("CliffWalking-v1"))
    assert "no time limit" in str(err.value) and "max_episode_steps" in str(err.value)
    env = make_env("CliffWalking-v1", {"max_episode_steps": 30})
    policy = TabularPolicy.uniform(48, 4)
    exact = exact_returns(finite_model(env), policy)[0]
    ok, figures = _within(exact, evaluate_policy(env, policy, 1000, seed=3, method="env"))
    assert ok, figures


def test_toytext_with_external_memory():
    """External memory composes with the table model (the product over (state, memory))."""
    env = make_env("FrozenLake-v1", external_memory=2)
    m = finite_model(env)
    assert (m.n_states, m.n_observations, m.n_actions) == (34, 32, 8)
    # memory is ignored by a policy that ignores it: same value as the plain world
    plain = exact_returns(finite_model(make_env("FrozenLake-v1")), TabularPolicy.uniform(16, 4))
    assert exact_returns(m, TabularPolicy.uniform(32, 8)) == pytest.approx(plain, abs=1e-12)


def test_table_model_refuses_foreign_wrappers_and_bad_tables():
    class Shift(gymnasium.ObservationWrapper):
        def observation(self, obs):
            return obs

    with pytest.raises(WorldError, match="through the wrapper Shift"):
        finite_model(Shift(gymnasium.make("FrozenLake-v1")))
    with pytest.raises(WorldError, match="leads to state 7"):
        model_from_table({0: {0: [(1.0, 7, 0.0, False)]}}, [1.0], 5, 1)
    with pytest.raises(WorldError, match="sums to 0.5"):
        model_from_table({0: {0: [(0.5, 0, 0.0, False)]}}, [1.0], 5, 1)


def test_exact_cli_on_frozenlake(tmp_path, capsys):
    policy = tmp_path / "p.json"
    policy.write_text(json.dumps(TabularPolicy.uniform(16, 4).to_spec()))
    with pytest.raises(SystemExit) as exc:
        main(["exact", "FrozenLake-v1", "--policy", str(policy), "--json"])
    out = capsys.readouterr().out
    assert exc.value.code == 0
    value = json.loads(out)["sources"]["reward"]["value"]
    assert value == pytest.approx(exact_returns(finite_model(make_env("FrozenLake-v1")), TabularPolicy.uniform(16, 4))[0])


# ---------------------------------------------------------------- ids: deprecated, files, module:EnvId
def test_deprecated_id_keeps_gymnasiums_message(tmp_path, capsys):
    """CliffWalking-v0 is deprecated in the installed gymnasium: its message, not a guess."""
    with pytest.raises(WorldError) as err:
        make_env("CliffWalking-v0")
    text = str(err.value)
    assert "deprecated" in text and "CliffWalking-v1" in text and "did you mean" not in text.lower()
    policy = tmp_path / "p.json"
    policy.write_text(json.dumps(TabularPolicy.uniform(48, 4).to_spec()))
    with pytest.raises(SystemExit) as exc:
        main(["exact", "CliffWalking-v0", "--policy", str(policy)])
    err_text = capsys.readouterr().err
    assert exc.value.code == 1
    assert "Please use `CliffWalking-v1` instead" in err_text and err_text.count("\n") == 1


def test_unknown_id_shows_gymnasiums_message():
    with pytest.raises(WorldError) as err:
        make_env("FrozenLake-v9")
    text = str(err.value)
    assert "Environment version `v9` for environment `FrozenLake` doesn't exist" in text and "\n" not in text


WORLD_FILE = """
import numpy as np
from isreplay.worlds import FiniteWorldEnv, deterministic_model

def make(n_cells=4, horizon=6):
    cells = np.arange(n_cells)
    nxt = np.stack([np.maximum(cells - 1, 0), np.minimum(cells + 1, n_cells - 1)], axis=1)
    rewards = (nxt == n_cells - 1).astype(float)[..., None]
    return FiniteWorldEnv(deterministic_model(nxt, cells, rewards, start=0, horizon=horizon,
                                              n_observations=n_cells, sources=("reward",)))

NOT_CALLABLE = 3

def broken():
    raise RuntimeError("boom")
"""


def test_world_from_a_file(tmp_path):
    """``path/to/file.py:callable`` loads the file as a module (kwargs passed on)."""
    path = tmp_path / "corridor.py"
    path.write_text(textwrap.dedent(WORLD_FILE))
    env = make_env(f"{path}:make", {"n_cells": 3, "horizon": 4})
    m = finite_model(env)
    assert (m.n_states, m.horizon) == (3, 4)
    right = TabularPolicy(np.tile([0.0, 1.0], (3, 1)))
    assert exact_returns(m, right)[0] == 3.0  # cells 1, 2, 2, 2: paid on the last three steps
    # a store remembers the reference, and simulating again from it works
    api.simulate_to_store(f"{path}:make", right, 3, tmp_path / "s", seed=0, env_kwargs={"n_cells": 3, "horizon": 4})
    assert Store.open(tmp_path / "s").info.world_id == f"{path}:make"


@pytest.mark.parametrize(
    "ref,message",
    [
        ("{d}/missing.py:make", "cannot read"),
        ("{d}/corridor.py:nothing", "has no attribute 'nothing'"),
        ("{d}/corridor.py:NOT_CALLABLE", "is not callable"),
        ("{d}/syntax.py:make", "SyntaxError"),
    ],
)
def test_world_file_errors(tmp_path, ref, message):
    (tmp_path / "corridor.py").write_text(textwrap.dedent(WORLD_FILE))
    (tmp_path / "syntax.py").write_text("def make(:\n")
    with pytest.raises(WorldError) as err:
        make_env(ref.format(d=tmp_path))
    assert message in str(err.value) and "\n" not in str(err.value)


def test_module_envid_deep_sea_treasure(tmp_path):
    """Gymnasium's ``module:EnvId``: deep-sea-treasure, its sources named, its (row, column)
    grid read as Discrete(144); simulate and estimate run on it (issue 17)."""
    pytest.importorskip("mo_gymnasium")
    env = make_env("mo_gymnasium:deep-sea-treasure-v0")
    assert isinstance(env, GridObservation) and env.observation_space == gymnasium.spaces.Discrete(144)
    assert reward_sources(env) == ("treasure", "time")
    assert grid_info(env) == {"shape": [12, 12], "low": [0, 0]}
    obs, _ = env.reset(seed=0)
    assert obs == 0 and np.array_equal(env.decode(obs), [0, 0])
    obs, reward, terminated, _, _ = env.step(1)  # down from (0, 0) finds the first treasure
    assert np.array_equal(env.decode(obs), [1, 0]) and obs == 12 and terminated
    np.testing.assert_allclose(reward, [0.7, -1.0], rtol=1e-6)
    # the continuous reading stays available
    assert isinstance(make_env("mo_gymnasium:deep-sea-treasure-v0", grid="box").observation_space, gymnasium.spaces.Box)
    # the bare id works too, once mo-gymnasium is installed
    assert make_env("deep-sea-treasure-v0").observation_space.n == 144
    behaviour = TabularPolicy.uniform(144, 4)
    out = api.simulate_to_store("mo_gymnasium:deep-sea-treasure-v0", behaviour, 40, tmp_path / "s", seed=0)
    assert set(out["mean_return"]) == {"treasure", "time"}
    info = json.loads((tmp_path / "s" / "store.json").read_text())
    assert info["sources"] == ["treasure", "time"] and info["observation_space"]["n"] == 144
    est = api.estimate_from_store(tmp_path / "s", behaviour)
    assert est.sources["time"].value == pytest.approx(out["mean_return"]["time"])


def test_registered_worlds():
    mine = registered_worlds()
    assert [r["id"] for r in mine] == list(WORLDS)
    everything = {r["id"]: r for r in registered_worlds(all=True)}
    assert set(WORLDS) <= set(everything) and "FrozenLake-v1" in everything
    assert everything["FrozenLake-v1"]["max_episode_steps"] == 100
    if importlib.util.find_spec("mo_gymnasium") is not None:
        row = everything["mo_gymnasium:deep-sea-treasure-v0"]
        assert row["package"] == "mo_gymnasium"
        assert make_env(row["id"]).observation_space.n == 144


# ---------------------------------------------------------------- vector rewards
def _vector_world(k, name="Vec"):
    cls = type(name, (gymnasium.Env,), {
        "observation_space": gymnasium.spaces.Discrete(1),
        "action_space": gymnasium.spaces.Discrete(1),
        "reward_space": gymnasium.spaces.Box(-1.0, 1.0, shape=(k,)),
        "reset": lambda self, *, seed=None, options=None: (0, {}),
        "step": lambda self, a: (0, np.zeros(k), True, False, {}),
    })
    return cls()


def test_reward_sources_through_wrappers_and_numbering():
    """reward_space read on env.unwrapped through a TimeLimit; unnamed sources reward0.."""
    env = gymnasium.wrappers.TimeLimit(_vector_world(3), 5)
    assert reward_sources(env) == ("reward0", "reward1", "reward2")
    assert reward_sources(gymnasium.wrappers.TimeLimit(_vector_world(1), 5)) == ("reward",)


def test_known_reward_sources_need_a_matching_count(monkeypatch):
    env = _vector_world(2, name="Twin")
    monkeypatch.setitem(KNOWN_REWARD_SOURCES, f"{type(env).__module__.split('.')[0]}:Twin", ("a", "b"))
    assert reward_sources(env) == ("a", "b")
    monkeypatch.setitem(KNOWN_REWARD_SOURCES, f"{type(env).__module__.split('.')[0]}:Twin", ("a", "b", "c"))
    assert reward_sources(env) == ("reward0", "reward1")


# ---------------------------------------------------------------- integer grids
@pytest.mark.parametrize(
    "space",
    [
        gymnasium.spaces.Box(np.array([0, -2]), np.array([11, 3]), dtype=np.int32),
        gymnasium.spaces.Box(0, 2, shape=(2, 3), dtype=np.int64),
        gymnasium.spaces.MultiDiscrete([3, 4, 2], start=[1, 0, -1]),
        gymnasium.spaces.MultiBinary(4),
        gymnasium.spaces.Tuple([gymnasium.spaces.Discrete(4, start=2), gymnasium.spaces.Discrete(3)]),
    ],
    ids=["box", "box-2d", "multidiscrete", "multibinary", "tuple"],
)
def test_grid_round_trip(space):
    """index ↔ coordinates: every index decodes to a cell that encodes back to it, the
    order is row-major (C), and a sampled observation survives the wrapper's round trip."""
    g = grid_of(space)
    n = g.n
    coords = decode_grid(np.arange(n), g.shape, g.low)
    np.testing.assert_array_equal(encode_grid(coords, g.shape, g.low), np.arange(n))
    np.testing.assert_array_equal(coords[1] - coords[0], [0] * (len(g.shape) - 1) + [1])  # last coordinate fastest
    np.testing.assert_array_equal(coords[0], g.low)

    class World(gymnasium.Env):
        observation_space = space
        action_space = gymnasium.spaces.Discrete(1)

    wrapped = GridObservation(World())
    assert wrapped.observation_space.n == n
    space.seed(0)
    for _ in range(20):
        obs = space.sample()
        index = wrapped.observation(obs)
        assert 0 <= index < n
        back = wrapped.decode(index)
        assert back == obs if isinstance(obs, tuple) else np.array_equal(back, obs)


def test_grid_index_is_row_major():
    """Deep-sea-treasure's (row, column) = (2, 5) is 2·12 + 5 = 29."""
    assert encode_grid([2, 5], [12, 12], [0, 0]) == 29
    np.testing.assert_array_equal(decode_grid(29, [12, 12], [0, 0]), [2, 5])
    with pytest.raises(WorldError, match="outside"):
        encode_grid([12, 0], [12, 12], [0, 0])
    with pytest.raises(WorldError, match="outside"):
        decode_grid(144, [12, 12], [0, 0])


def test_what_is_not_a_grid():
    assert grid_of(gymnasium.spaces.Box(0.0, 1.0, shape=(2,))) is None  # float
    assert grid_of(gymnasium.spaces.Box(np.iinfo(np.int64).min, 3, shape=(2,), dtype=np.int64)) is None
    assert grid_of(gymnasium.spaces.Discrete(3)) is None
    with pytest.raises(WorldError, match="grid"):
        make_env("FrozenLake-v1", grid="hex")


def test_grid_world_supports_tabular_and_external_memory(tmp_path):
    """A grid world takes a tabular policy and external memory (it is discrete now)."""
    pytest.importorskip("mo_gymnasium")
    env = make_env("mo_gymnasium:deep-sea-treasure-v0", external_memory=2)
    assert isinstance(env, ExternalMemory) and env.observation_space.n == 288


# ---------------------------------------------------------------- box observations, linear features
def test_cartpole_linear_boltzmann_simulate_and_estimate(tmp_path):
    """CartPole-v1 with a Boltzmann policy over `linear:4:2` features through
    simulate_to_store and estimate_from_store (issue 13): on-policy the normalised
    estimate is the sample mean exactly; a nearby target is estimated near its value."""
    behaviour = BoltzmannPolicy([0.0, 0.0, 0.0, -1.0, 0.0], "linear:4:2")  # left when the pole leans left
    out = api.simulate_to_store("CartPole-v1", behaviour, 150, tmp_path / "s", seed=0)
    info = Store.open(tmp_path / "s").info
    assert info.observation_space.type == "box" and info.observation_space.dim == 4
    on = api.estimate_from_store(tmp_path / "s", behaviour)
    assert on.sources["reward"].value == pytest.approx(out["mean_return"]["reward"], rel=1e-12)
    target = BoltzmannPolicy([0.0, 0.0, 0.0, -1.5, -0.2], "linear:4:2")
    est = api.estimate_from_store(tmp_path / "s", target).sources["reward"]
    truth = api.evaluate_in_env("CartPole-v1", target, 300, seed=1)["sources"]["reward"]
    assert abs(est.value - truth["value"]) <= 3 * np.hypot(est.stderr, truth["stderr"]), (est, truth)
    # the spec names the sized map, so it loads back without the world
    assert target.to_spec()["features"] == "linear:4:2"


def test_linear_features_refused_on_discrete_worlds():
    with pytest.raises(PolicyError, match="continuous observations"):
        api.exact_for_env("FrozenLake-v1", BoltzmannPolicy.zeros("linear:1:4"))
