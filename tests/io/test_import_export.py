"""Logs from other systems (issue 14): step logs with RLlib's names, Minari datasets,
export → import round trips, and bad input refused with its row and column."""

from __future__ import annotations

import json
import math

import numpy as np
import polars as pl
import pytest

from isreplay.api import estimate_from_store, store_info_for_env
from isreplay.cli import main
from isreplay.data import Trial
from isreplay.policies import BoltzmannPolicy, TabularPolicy, policy_from_spec
from isreplay.simulate import run_trials
from isreplay.store import Store
from isreplay.worlds import make_env

from helpers import tree_digest

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning:minari")

LR = "isreplay/LeftRight-v0"
COOP = "isreplay/Cooperate-v0"
ROBOT = "isreplay/RobotCollision-v0"
A_SPEC = {"class": "tabular", "probs": [[0.3, 0.7], [0.8, 0.2]]}
B_SPEC = {"class": "tabular", "probs": [[0.6, 0.4], [0.9, 0.1]]}
TARGET_SPEC = {"class": "tabular", "probs": [[0.4, 0.6], [0.7, 0.3]]}


def run(capsys, *args):
    """Run the CLI in-process; returns (exit code, stdout, stderr)."""
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in args])
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


def write_spec(path, spec):
    path.write_text(json.dumps(spec))
    return path


def step_logp(policy: TabularPolicy, t: Trial) -> np.ndarray:
    return np.log(policy.probs[t.observations, t.actions])


def estimates(store, target) -> list[float]:
    out = []
    for normalized in (True, False):
        d = estimate_from_store(store, target, normalized=normalized).to_dict()
        out += [s["value"] for s in d["sources"].values()]
    return out


@pytest.fixture(scope="module")
def lr_trials():
    """Left-right trials under two behaviour policies (20 each)."""
    env = make_env(LR)
    out = {}
    for name, spec, seed in (("A", A_SPEC, 1), ("B", B_SPEC, 2)):
        pol = policy_from_spec(spec)
        out[name] = (pol, run_trials(env, pol, 20, seed=seed))
    return out


def rllib_frame(lr_trials, with_prob=True, with_ids=False) -> pl.DataFrame:
    """The trials as an RLlib-style long table: eps_id, t, obs, actions, rewards, action_prob."""
    parts = []
    k = 0
    for name, (pol, trials) in lr_trials.items():
        for tr in trials:
            T = tr.n_steps
            d = {"eps_id": [f"ep{k}"] * T, "t": np.arange(T), "obs": tr.observations, "actions": tr.actions,
                 "rewards": tr.rewards[:, 0]}
            if with_prob:
                d["action_prob"] = np.exp(step_logp(pol, tr))
            if with_ids:
                d["policy_id"] = [name] * T
            parts.append(pl.DataFrame(d))
            k += 1
    return pl.concat(parts)


def native_store(path, lr_trials, logged: bool) -> Store:
    """The same trials written natively: spec'd rows, or spec-less rows with behavior_logp."""
    s = Store.create(path, store_info_for_env(make_env(LR), LR, {}, None))
    for name, (pol, trials) in lr_trials.items():
        if logged:
            s.append([Trial(t.observations, t.actions, t.rewards, behavior_logp=np.log(np.exp(step_logp(pol, t))))
                      for t in trials], None, policy_id=name)
        else:
            s.append(trials, pol)
    return s


# --------------------------------------------------------------------------- RLlib step logs
def test_rllib_csv_with_action_prob_gives_native_estimates(tmp_path, capsys, lr_trials):
    log = tmp_path / "rllib.csv"
    rllib_frame(lr_trials).write_csv(log)
    native_store(tmp_path / "native", lr_trials, logged=True)
    code, out, err = run(capsys, "import", log, "--store", tmp_path / "imported", "--world", LR, "--json")
    assert code == 0, err
    d = json.loads(out)
    assert d["n_trials"] == 40 and d["n_steps"] == 40 * 100 and d["sources"] == ["reward"]
    assert d["trials_per_policy"] == {"logged": 40}
    target = TabularPolicy(np.array(TARGET_SPEC["probs"]))
    assert estimates(tmp_path / "imported", target) == pytest.approx(estimates(tmp_path / "native", target), rel=1e-9)
    # without --world the spaces come from the observed ranges (2 observations, 2 actions)
    code, out, err = run(capsys, "import", log, "--store", tmp_path / "observed")
    assert code == 0, err
    assert Store.open(tmp_path / "observed").info.observation_space.n == 2
    assert estimates(tmp_path / "observed", target) == pytest.approx(estimates(tmp_path / "native", target), rel=1e-9)


def test_rllib_csv_with_behaviour_policy_per_id_gives_mixture_estimates(tmp_path, capsys, lr_trials):
    log = tmp_path / "rllib.csv"
    rllib_frame(lr_trials, with_prob=False, with_ids=True).write_csv(log)
    native_store(tmp_path / "native", lr_trials, logged=False)
    a, b = write_spec(tmp_path / "a.json", A_SPEC), write_spec(tmp_path / "b.json", B_SPEC)
    code, out, err = run(capsys, "import", log, "--store", tmp_path / "imported", "--world", LR,
                         "--behaviour-policy", f"A={a}", "--behaviour-policy", f"B={b}", "--json")
    assert code == 0, err
    d = json.loads(out)
    native = Store.open(tmp_path / "native")
    assert sorted(d["trials_per_policy"].values()) == [20, 20]
    assert set(d["trials_per_policy"]) == set(native.load_policies())  # the spec'd ids (mixture weights)
    target = TabularPolicy(np.array(TARGET_SPEC["probs"]))
    assert estimates(tmp_path / "imported", target) == pytest.approx(estimates(tmp_path / "native", target), rel=1e-9)
    # an id without a spec and without probabilities is refused, naming the episode
    code, out, err = run(capsys, "import", log, "--store", tmp_path / "partial", "--behaviour-policy", f"A={a}")
    assert code == 1 and "no behaviour probability" in err and "'B'" in err
    assert not (tmp_path / "partial").exists()
    # a behaviour id that is not in the log is a typo, not a no-op
    code, out, err = run(capsys, "import", log, "--store", tmp_path / "typo", "--behaviour-policy", f"A={a}",
                         "--behaviour-policy", f"B={b}", "--behaviour-policy", f"C={b}")
    assert code == 1 and "behaviour id 'C' is not in" in err
    assert not (tmp_path / "typo").exists()


def test_parquet_log_with_obs_vector_columns_and_logp(tmp_path, capsys):
    """Several numeric observation columns make a box observation; action_logp is read."""
    df = pl.DataFrame({"episode": ["a", "a", "b"], "step": [0, 1, 0], "x": [0.5, 0.25, -1.0], "y": [0.0, 1.0, 2.0],
                       "act": [0, 2, 1], "goal": [0.0, 1.0, 0.0], "hits": [0.0, -1.0, 0.0],
                       "lp": [math.log(0.5), math.log(0.25), math.log(0.5)]})
    df.write_parquet(tmp_path / "log.parquet")
    code, out, err = run(capsys, "import", tmp_path / "log.parquet", "--store", tmp_path / "s", "--episode-col", "episode",
                         "--step-col", "step", "--obs-col", "x", "--obs-col", "y", "--action-col", "act",
                         "--reward-col", "goal", "--reward-col", "hits", "--logp-col", "lp", "--json")
    assert code == 0, err
    info = Store.open(tmp_path / "s").info
    assert info.sources == ("goal", "hits") and info.observation_space.to_json() == {
        "type": "box", "shape": [2], "low": [-1.0, 0.0], "high": [0.5, 2.0]}
    assert info.action_space.n == 3
    data = Store.open(tmp_path / "s").load()
    assert data.logged_logp == pytest.approx([math.log(0.125), math.log(0.5)])


def test_parquet_list_obs_and_named_reward_columns_follow_the_world(tmp_path, capsys):
    """RLlib's vector ``obs`` as a list column; rewards_<source> columns in any order."""
    df = pl.DataFrame({"eps_id": [7, 7, 8], "t": [0, 1, 0], "obs": [[0.5, 1.0], [0.1, 0.2], [1.0, 2.0]],
                       "actions": [0, 1, 2], "rewards_collisions": [0.0, -1.0, 0.0], "rewards_goal": [1.0, 0.0, 0.0],
                       "action_logp": [math.log(0.5)] * 3})
    df.write_parquet(tmp_path / "log.parquet")
    code, out, err = run(capsys, "import", tmp_path / "log.parquet", "--store", tmp_path / "s", "--world", ROBOT)
    assert code == 0, err
    s = Store.open(tmp_path / "s")
    assert s.info.sources == ("goal", "collisions") and s.info.world_id == ROBOT
    data = s.load()
    assert data.batch.returns.tolist() == [[1.0, -1.0], [0.0, 0.0]]
    assert data.batch.observations.tolist() == [[0.5, 1.0], [0.1, 0.2], [1.0, 2.0]]


# --------------------------------------------------------------------------- Minari
def _buffers(trials, probs=None):
    from minari.data_collector import EpisodeBuffer

    out = []
    for i, t in enumerate(trials):
        T = t.n_steps
        infos = {} if probs is None else {"prob": np.concatenate([[1.0], probs[i]])}
        out.append(EpisodeBuffer(
            id=i, observations=np.concatenate([t.observations, t.observations[-1:]]), actions=t.actions,
            rewards=t.rewards[:, 0], terminations=np.zeros(T, bool), truncations=np.arange(T) == T - 1, infos=infos))
    return out


def test_minari_dataset_with_behaviour_policy_gives_native_estimates(tmp_path, capsys, monkeypatch, lr_trials):
    minari = pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    env = make_env(LR)
    for name, (pol, trials) in lr_trials.items():
        minari.create_dataset_from_buffers(
            dataset_id=f"lr/{name.lower()}-v0", buffer=_buffers(trials), env=env, data_format="hdf5",
            algorithm_name="test", author="t", author_email="t", code_permalink="t", description="t")
    native_store(tmp_path / "native", lr_trials, logged=False)
    for name, spec in (("a", A_SPEC), ("b", B_SPEC)):
        code, out, err = run(capsys, "import", f"minari:lr/{name}-v0", "--store", tmp_path / "imported",
                             "--behaviour-policy", write_spec(tmp_path / f"{name}.json", spec), "--json")
        assert code == 0, err
        assert json.loads(out)["world"] == LR  # from the dataset's env spec
    target = TabularPolicy(np.array(TARGET_SPEC["probs"]))
    assert estimates(tmp_path / "imported", target) == pytest.approx(estimates(tmp_path / "native", target), rel=1e-9)
    # per-step probabilities from an infos key, by local path; and a missing key is one line
    pol, trials = lr_trials["A"]
    probs = [np.exp(step_logp(pol, t)) for t in trials]
    minari.create_dataset_from_buffers(
        dataset_id="lr/aprob-v0", buffer=_buffers(trials, probs), env=env, data_format="hdf5",
        algorithm_name="test", author="t", author_email="t", code_permalink="t", description="t")
    path = tmp_path / "datasets" / "lr" / "aprob-v0"
    code, out, err = run(capsys, "import", f"minari:{path}", "--store", tmp_path / "logged", "--propensity-info", "prob")
    assert code == 0, err
    data = Store.open(tmp_path / "logged").load()
    assert data.policies == [None] and np.all(np.isfinite(data.logged_logp))
    code, out, err = run(capsys, "import", f"minari:{path}", "--store", tmp_path / "nokey", "--propensity-info", "p")
    assert code == 1 and "no key 'p'" in err and len(err.strip().splitlines()) == 1


def test_minari_bad_values_name_the_episode_and_step(tmp_path, capsys, monkeypatch, lr_trials):
    minari = pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    pol, trials = lr_trials["A"]
    bad = list(trials[:3])
    acts = bad[1].actions.copy()
    acts[3] = 5
    bad[1] = Trial(bad[1].observations, acts, bad[1].rewards)
    probs = [np.exp(step_logp(pol, t)) for t in trials[:3]]
    probs[2] = probs[2].copy()
    probs[2][7] = 1.25
    minari.create_dataset_from_buffers(
        dataset_id="lr/bad-v0", buffer=_buffers(bad, probs), env=make_env(LR), data_format="hdf5",
        algorithm_name="test", author="t", author_email="t", code_permalink="t", description="t")
    code, out, err = run(capsys, "import", "minari:lr/bad-v0", "--store", tmp_path / "s", "--propensity-info", "prob")
    assert code == 1 and len(err.strip().splitlines()) == 1
    assert "column 'actions', episode 1 step 3: action 5 is outside the action space" in err
    assert "(and 1 more problem)" in err and not (tmp_path / "s").exists()
    code, out, err = run(capsys, "import", "minari:lr/bad-v0", "--store", tmp_path / "s", "--propensity-info", "prob",
                         "--skip-bad-episodes", "--json")
    assert code == 0, err
    d = json.loads(out)
    assert d["n_trials"] == 1 and [s["episode"] for s in d["skipped"]] == ["1", "2"]
    assert "probability 1.25 is outside (0, 1]" in d["skipped"][1]["problem"]


def test_minari_missing_extra_says_how_to_install(tmp_path, capsys, monkeypatch):
    import builtins

    real = builtins.__import__

    def no_minari(name, *a, **k):
        if name == "minari" or name.startswith("minari."):
            raise ImportError("no minari")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_minari)
    code, out, err = run(capsys, "import", "minari:lr/a-v0", "--store", tmp_path / "s")
    assert code == 1 and "pip install 'isreplay[minari]'" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "s").exists()


# --------------------------------------------------------------------------- round trips
def _simulated_store(path, world, behaviours, n=15):
    env = make_env(world)
    s = Store.create(path, store_info_for_env(env, world, {}, None))
    for k, pol in enumerate(behaviours):
        s.append(run_trials(env, pol, n, seed=10 + k), pol)
    return s


ROUND_TRIPS = {
    "leftright": (LR, lambda: [policy_from_spec(A_SPEC), policy_from_spec(B_SPEC)],
                  lambda: policy_from_spec(TARGET_SPEC)),
    "cooperate": (COOP, lambda: [TabularPolicy(np.full((7, 3), 1 / 3)),
                                 TabularPolicy(np.tile([0.2, 0.3, 0.5], (7, 1)))],
                  lambda: TabularPolicy(np.tile([0.3, 0.3, 0.4], (7, 1)))),
    "robot": (ROBOT, lambda: [BoltzmannPolicy(np.zeros(6), "robot"), BoltzmannPolicy(np.linspace(-0.5, 0.5, 6), "robot")],
              lambda: BoltzmannPolicy(np.linspace(0.2, -0.3, 6), "robot")),
}


@pytest.mark.parametrize("suffix", [".parquet", ".csv"])
@pytest.mark.parametrize("world", sorted(ROUND_TRIPS))
def test_export_steps_then_import_gives_identical_estimates(tmp_path, capsys, world, suffix):
    env_id, behaviours, target = ROUND_TRIPS[world]
    _simulated_store(tmp_path / "orig", env_id, behaviours())
    out = tmp_path / f"log{suffix}"
    code, stdout, err = run(capsys, "export", tmp_path / "orig", "--format", "steps", "--out", out, "--json")
    assert code == 0, err
    d = json.loads(stdout)
    assert d["n_trials"] == 30
    cols = pl.read_parquet(out).columns if suffix == ".parquet" else pl.read_csv(out).columns
    if world == "cooperate":
        assert {"rewards_source1", "rewards_source2"} <= set(cols) and "rewards" not in cols
    if world == "robot":
        assert {"obs_0", "obs_1"} <= set(cols)
    code, stdout, err = run(capsys, "import", out, "--store", tmp_path / "back", "--json")
    assert code == 0, err
    orig, back = Store.open(tmp_path / "orig"), Store.open(tmp_path / "back")
    assert back.info == orig.info
    assert set(back.load_policies()) == set(orig.load_policies())
    assert estimates(tmp_path / "back", target()) == pytest.approx(estimates(tmp_path / "orig", target()), rel=1e-12)


@pytest.mark.parametrize("world", ["cooperate", "robot"])
def test_export_minari_then_import_gives_identical_estimates(tmp_path, capsys, monkeypatch, world):
    pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    env_id, behaviours, target = ROUND_TRIPS[world]
    _simulated_store(tmp_path / "orig", env_id, behaviours())
    code, out, err = run(capsys, "export", tmp_path / "orig", "--format", "minari", "--out", "isr/round-v0")
    assert code == 0, err
    code, out, err = run(capsys, "import", "minari:isr/round-v0", "--store", tmp_path / "back")
    assert code == 0, err
    assert Store.open(tmp_path / "back").info == Store.open(tmp_path / "orig").info
    assert estimates(tmp_path / "back", target()) == pytest.approx(estimates(tmp_path / "orig", target()), rel=1e-12)


# --------------------------------------------------------------------------- bad input
def _good_frame() -> pl.DataFrame:
    """Three episodes of three steps, RLlib's names, with probabilities and behaviour ids."""
    return pl.DataFrame({
        "eps_id": ["e1"] * 3 + ["e2"] * 3 + ["e3"] * 3,
        "t": [0, 1, 2] * 3,
        "obs": [0, 1, 1, 0, 0, 1, 1, 1, 0],
        "actions": [1, 0, 1, 0, 0, 1, 1, 1, 0],
        "rewards": ["0", "1", "0", "0", "0", "1", "1", "0", "0"],
        "action_prob": [0.5] * 9,
        "policy_id": ["A"] * 3 + ["B"] * 6,
    })


def _drop_row(df, i):
    return pl.concat([df.slice(0, i), df.slice(i + 1)])


def _set(df, col, i, value, dtype=None):
    vals = df.get_column(col).to_list()
    vals[i] = value
    return df.with_columns(pl.Series(col, vals, dtype=dtype or df.schema[col]))


#: case -> (the bad frame, expected row, column, distinctive text)
BAD = {
    "missing step": (lambda df: _drop_row(df, 4), 5, "t", "step 1 is missing"),
    "repeated step": (lambda df: pl.concat([df.slice(0, 5), df.slice(4, 1), df.slice(5)]), 6, "t", "step 1 is repeated"),
    "probability above 1": (lambda df: _set(df, "action_prob", 7, 1.5), 8, "action_prob", "probability 1.5 is outside (0, 1]"),
    "probability 0": (lambda df: _set(df, "action_prob", 2, 0.0), 3, "action_prob", "probability 0 is outside (0, 1]"),
    "negative probability": (lambda df: _set(df, "action_prob", 2, -0.25), 3, "action_prob", "probability -0.25 is outside"),
    "non-numeric reward": (lambda df: _set(df, "rewards", 5, "abc"), 6, "rewards", "the reward is not a number"),
    "NaN reward": (lambda df: _set(df, "rewards", 1, "nan"), 2, "rewards", "reward nan is not a finite number"),
    "action outside the space": (lambda df: _set(df, "actions", 8, 2), 9, "actions", "action 2 is outside the action space"),
    "negative action": (lambda df: _set(df, "actions", 0, -1), 1, "actions", "action -1 is outside the action space"),
    "split behaviour ids": (lambda df: _set(df, "policy_id", 5, "A"), 6, "policy_id", "split across two behaviour ids"),
}


@pytest.mark.parametrize("case", sorted(BAD))
@pytest.mark.parametrize("existing", [False, True])
def test_bad_input_is_one_line_with_row_and_column_and_imports_nothing(tmp_path, capsys, case, existing):
    make, row, column, text = BAD[case]
    log = tmp_path / "bad.csv"
    make(_good_frame()).write_csv(log)
    store = tmp_path / "store"
    world = ["--world", LR] if case == "action outside the space" else []
    if existing:
        Store.create(store, store_info_for_env(make_env(LR), LR, {}, None))
        before = tree_digest(store)
    code, out, err = run(capsys, "import", log, "--store", store, *world)
    assert code == 1
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("isreplay: error: ")
    assert f"row {row}, column '{column}'" in lines[0] and text in lines[0], lines[0]
    assert "nothing was imported" in lines[0] and "more problem" not in lines[0]  # one bad value, one problem
    if existing:
        assert tree_digest(store) == before
    else:
        assert not store.exists()


def test_skip_bad_episodes_imports_the_rest_and_lists_them(tmp_path, capsys):
    df = _set(_set(_good_frame(), "action_prob", 1, 2.0), "rewards", 7, "x")
    df.write_csv(tmp_path / "bad.csv")
    code, out, err = run(capsys, "import", tmp_path / "bad.csv", "--store", tmp_path / "s", "--skip-bad-episodes", "--json")
    assert code == 0, err
    d = json.loads(out)
    assert d["n_trials"] == 1 and d["n_skipped"] == 2
    assert [(s["episode"], s["row"], s["column"]) for s in d["skipped"]] == [("e1", 2, "action_prob"), ("e3", 8, "rewards")]
    assert Store.open(tmp_path / "s").validate() == []
    code, out, err = run(capsys, "import", tmp_path / "bad.csv", "--store", tmp_path / "t", "--skip-bad-episodes")
    assert code == 0 and "skipped episode e1: row 2, column 'action_prob'" in err


def test_steps_counted_from_first_step(tmp_path, capsys):
    df = _good_frame().with_columns(pl.col("t") + 1)
    df.write_csv(tmp_path / "one.csv")
    code, out, err = run(capsys, "import", tmp_path / "one.csv", "--store", tmp_path / "s")
    assert code == 1 and "row 1, column 't', episode e1: step 0 is missing (the next step logged is 1)" in err
    code, out, err = run(capsys, "import", tmp_path / "one.csv", "--store", tmp_path / "s", "--first-step", "1")
    assert code == 0, err
    _set(df.with_columns(pl.col("t").cast(pl.String)), "t", 1, "1.5").write_csv(tmp_path / "frac.csv")
    code, out, err = run(capsys, "import", tmp_path / "frac.csv", "--store", tmp_path / "f", "--first-step", "1")
    assert code == 1 and "row 2, column 't', episode e1: step 1.5 is not an integer step index" in err


def test_missing_column_and_unreadable_file_are_one_line(tmp_path, capsys):
    _good_frame().drop("actions").write_csv(tmp_path / "noact.csv")
    code, out, err = run(capsys, "import", tmp_path / "noact.csv", "--store", tmp_path / "s")
    assert code == 1 and "column 'actions' (--action-col) is not in the log" in err and len(err.strip().splitlines()) == 1
    (tmp_path / "x.parquet").write_bytes(b"not parquet")
    code, out, err = run(capsys, "import", tmp_path / "x.parquet", "--store", tmp_path / "s")
    assert code == 1 and "cannot read" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "s").exists()


def test_logged_probabilities_contradicting_the_spec_are_refused(tmp_path, capsys):
    df = _good_frame()
    a = write_spec(tmp_path / "a.json", {"class": "tabular", "probs": [[0.5, 0.5], [0.5, 0.5]]})
    df.write_csv(tmp_path / "ok.csv")
    code, out, err = run(capsys, "import", tmp_path / "ok.csv", "--store", tmp_path / "ok", "--behaviour-policy", a)
    assert code == 0, err
    assert Store.open(tmp_path / "ok").validate() == []
    _set(df, "action_prob", 4, 0.25).write_csv(tmp_path / "bad.csv")
    code, out, err = run(capsys, "import", tmp_path / "bad.csv", "--store", tmp_path / "bad", "--behaviour-policy", a)
    assert code == 1 and "row 4, column 'action_prob', episode e2" in err and "spec gives" in err
    assert not (tmp_path / "bad").exists()
