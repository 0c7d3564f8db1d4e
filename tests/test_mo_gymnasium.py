"""MO-Gymnasium's worlds end to end (issue 17): the CLI on deep-sea-treasure with its
sources named, the integer grid's round trip through a store, and the benchmark's exact
models and claim (benchmarks/mo_gymnasium.py)."""

from __future__ import annotations

import importlib.util
import json
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

mo_gymnasium = pytest.importorskip("mo_gymnasium")

from isreplay.cli import main  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks" / "mo_gymnasium.py"
DST = "mo_gymnasium:deep-sea-treasure-v0"
RG = "mo_gymnasium:resource-gathering-v0"

pytestmark = pytest.mark.filterwarnings(
    r"ignore:.*(precision lowered by casting|reward returned by `step\(\)`)"
)


def run(capsys, *args):
    """Run the CLI in-process; returns (exit code, stdout, stderr)."""
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in args])
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


def bench():
    """benchmarks/mo_gymnasium.py under a name of its own (it shares the package's name)."""
    name = "mo_gymnasium_benchmark"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, BENCH)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


def dive_policy(column: int, p: float = 0.85) -> dict:
    """deep-sea-treasure (12 x 12 grid index r·12 + c): right along the surface to
    ``column``, then down; elsewhere up (back to the surface); other moves (1 - p)/3."""
    probs = np.full((144, 4), (1 - p) / 3)
    for r in range(12):
        for c in range(12):
            a = 3 if (r == 0 and c < column) else (1 if c == column else 0)
            probs[r * 12 + c, a] = p
    return {"class": "tabular", "probs": probs.tolist()}


def write(path: Path, spec: dict) -> Path:
    path.write_text(json.dumps(spec))
    return path


@pytest.fixture(scope="module")
def dst_store(tmp_path_factory):
    """A deep-sea-treasure store from the CLI: a uniform walk and two divers (to 0.7 and 23.7)."""
    root = tmp_path_factory.mktemp("dst")
    store = root / "store"
    uniform = write(root / "uniform.json", {"class": "tabular", "probs": np.full((144, 4), 0.25).tolist()})
    for i, pol in enumerate((uniform, write(root / "d0.json", dive_policy(0)), write(root / "d9.json", dive_policy(9)))):
        with pytest.raises(SystemExit) as exc:
            main(["simulate", DST, "--policy", str(pol), "--trials", "20", "--store", str(store), "--seed", str(100 * i)])
        assert exc.value.code == 0
    return store, root


# --------------------------------------------------------------------------- the CLI
def test_cli_simulate_names_the_sources_and_records_the_grid(capsys, tmp_path):
    pol = write(tmp_path / "p.json", dive_policy(9))
    code, out, err = run(capsys, "simulate", DST, "--policy", pol, "--trials", "5", "--store", tmp_path / "s", "--seed", "3")
    assert code == 0, err
    assert "mean return treasure:" in out and "mean return time:" in out
    info = json.loads((tmp_path / "s" / "store.json").read_text())
    assert info["world"]["id"] == DST and info["sources"] == ["treasure", "time"]
    assert info["observation_space"] == {"type": "discrete", "n": 144, "grid": {"shape": [12, 12], "low": [0, 0]}}
    code, out, err = run(capsys, "info", tmp_path / "s")
    assert code == 0 and "sources    treasure, time" in out


def test_cli_grid_box_keeps_the_coordinates_for_linear_features(capsys, tmp_path):
    """`--grid box` keeps the continuous reading: store.json holds the world's Box, a
    Boltzmann policy over linear features runs and is estimated on it, and a tabular
    policy is refused there (it needs the discrete reading)."""
    pol = write(tmp_path / "lin.json", {"class": "boltzmann", "weights": [0.0] * 9, "features": "linear:2:4"})
    store = tmp_path / "box"
    code, out, err = run(capsys, "simulate", DST, "--grid", "box", "--policy", pol, "--trials", "4",
                         "--store", store, "--seed", "0")
    assert code == 0, err
    info = json.loads((store / "store.json").read_text())
    assert info["observation_space"] == {"type": "box", "shape": [2], "low": [0.0, 0.0], "high": [11.0, 11.0]}
    code, out, err = run(capsys, "estimate", store, "--target", pol, "--json")
    assert code == 0 and json.loads(out)["sources"]["time"]["value"] is not None
    # the discrete reading does not join the box store
    tab = write(tmp_path / "tab.json", dive_policy(9))
    code, _, err = run(capsys, "simulate", DST, "--policy", tab, "--trials", "1", "--store", store, "--seed", "9")
    assert code == 1 and "observation space differs" in err


def test_cli_estimate_on_deep_sea_treasure(capsys, dst_store):
    store, root = dst_store
    code, out, err = run(capsys, "estimate", store, "--target", root / "d9.json", "--json")
    assert code == 0, err
    d = json.loads(out)
    assert d["n_trials"] == 60 and set(d["sources"]) == {"treasure", "time"}
    # the diver is one of the behaviour policies: its estimate rests on its own 20 trials and
    # sits near its exact value (exact model of benchmarks/mo_gymnasium.py)
    B = bench()
    from isreplay.exact import exact_returns
    from isreplay.policies import load_policy
    from isreplay.worlds import make_env

    truth = exact_returns(B.finite_model_of(make_env(DST)), load_policy(root / "d9.json"))
    assert truth[0] == pytest.approx(d["sources"]["treasure"]["value"], abs=4 * d["sources"]["treasure"]["stderr"] + 0.5)
    code, out, _ = run(capsys, "estimate", store, "--target", root / "d9.json")
    assert code == 0 and re.search(r"^  treasure: ", out, re.M) and re.search(r"^  time: ", out, re.M)


def test_cli_optimize_bounded_on_deep_sea_treasure(capsys, dst_store, tmp_path):
    store, root = dst_store
    out_pol = tmp_path / "best.json"
    code, out, err = run(capsys, "optimize", store, "--policy-class", "tabular", "--maximize", "treasure",
                         "--constraint", "time>=-25", "--out", out_pol, "--json")
    assert code == 0, err
    d = json.loads(out)
    assert d["method"] in ("single", "bounded") and d["feasible"] and set(d["sources"]) == {"treasure", "time"}
    assert d["sources"]["time"]["value"] >= -25 - 1e-9
    # the bounded search starts at the best sampled policy that meets the bound, and climbs
    from isreplay.api import estimate_from_store

    starts = [estimate_from_store(store, root / f).sources for f in ("uniform.json", "d0.json", "d9.json")]
    best = max(e["treasure"].value for e in starts if e["time"].value >= -25)
    assert d["sources"]["treasure"]["value"] >= best + 1.0, (d["sources"], best)
    assert len(json.loads(out_pol.read_text())["probs"]) == 144


def test_cli_learn_on_deep_sea_treasure(capsys, tmp_path):
    code, out, err = run(capsys, "learn", DST, "--store", tmp_path / "s", "--policy-class", "tabular",
                         "--maximize", "treasure", "--constraint", "time>=-30", "--trials", "4", "--seed", "0",
                         "--out", tmp_path / "p.json", "--json")
    assert code == 0, err
    d = json.loads(out)
    assert d["n_trials"] == 4 and d["n_new_trials"] == 4
    info = json.loads((tmp_path / "s" / "store.json").read_text())
    assert info["sources"] == ["treasure", "time"] and info["observation_space"]["grid"]["shape"] == [12, 12]
    assert (tmp_path / "p.json").exists()


def test_cli_frontier_on_deep_sea_treasure(capsys, dst_store, tmp_path):
    store, _ = dst_store
    png = tmp_path / "f.png"
    code, out, err = run(capsys, "frontier", store, "--policy-class", "tabular", "--sweep-constraint",
                         "time>=-20:-2:3", "--maximize", "treasure", "--judge", "evaluate", "--trials", "50",
                         "--reference", "0,-25", "--out", png, "--json")
    assert code == 0, err
    d = json.loads(out)
    assert d["sources"] == ["treasure", "time"] and d["reference_point"] == [0.0, -25.0]
    assert [p["label"] for p in d["points"]] == ["time>=-20", "time>=-11", "time>=-2"]
    assert all(p["mean_weight"] > 0 for p in d["points"]) and png.stat().st_size > 0
    assert d["hypervolume"] > 0
    # weight sweep, text output
    code, out, err = run(capsys, "frontier", store, "--policy-class", "tabular", "--sweep-weights", "2",
                         "--method", "sum", "--judge", "evaluate", "--trials", "20", "--out", png)
    assert code == 0, err
    assert "judged treasure" in out and "judged time" in out and "hypervolume" in out


def test_cli_frontier_exact_judge_needs_a_finite_model(capsys, dst_store, tmp_path):
    """deep-sea-treasure has no finite model in isreplay: --judge exact (the default) is
    one line and exit 1, never a traceback."""
    store, _ = dst_store
    code, out, err = run(capsys, "frontier", store, "--policy-class", "tabular", "--sweep-constraint",
                         "time>=-20:-2:2", "--out", tmp_path / "f.png")
    assert code == 1 and "no finite model" in err and len(err.strip().splitlines()) == 1


def test_cli_resource_gathering_sources(capsys, tmp_path):
    pol = write(tmp_path / "u.json", {"class": "tabular", "probs": np.full((1296, 4), 0.25).tolist()})
    code, out, err = run(capsys, "simulate", RG, "--policy", pol, "--trials", "10", "--store", tmp_path / "s", "--seed", "0")
    assert code == 0, err
    assert all(f"mean return {s}:" in out for s in ("enemy", "gold", "diamond"))
    code, out, err = run(capsys, "estimate", tmp_path / "s", "--target", pol, "--json")
    assert code == 0 and list(json.loads(out)["sources"]) == ["enemy", "gold", "diamond"]


# --------------------------------------------------------------------------- the grid's round trip
def _replay_raw(env_id: str, seed: int, actions) -> tuple[np.ndarray, np.ndarray]:
    """The raw MO-Gymnasium world (no isreplay wrapper) stepped with ``actions`` from
    ``reset(seed=seed)``: the observation before each action, and each reward vector."""
    env = mo_gymnasium.make(env_id.split(":", 1)[1])
    obs, _ = env.reset(seed=seed)
    seen, rewards = [], []
    for a in actions:
        seen.append(np.asarray(obs))
        obs, r, terminated, truncated, _ = env.step(int(a))
        rewards.append(np.asarray(r, dtype=float))
        if terminated or truncated:
            break
    return np.array(seen), np.array(rewards)


@pytest.mark.parametrize("env_id, shape", [(DST, [12, 12]), (RG, [6, 6, 6, 6])])
def test_grid_round_trip_gives_back_the_coordinates(capsys, tmp_path, env_id, shape):
    """The stored index and store.json's grid shape and low decode to the coordinates the
    raw world produced, trial by trial, for the same seed and the logged actions."""
    n = int(np.prod(shape))
    pol = write(tmp_path / "u.json", {"class": "tabular", "probs": np.full((n, 4), 0.25).tolist()})
    store = tmp_path / "s"
    code, _, err = run(capsys, "simulate", env_id, "--policy", pol, "--trials", "12", "--store", store, "--seed", "7")
    assert code == 0, err
    grid = json.loads((store / "store.json").read_text())["observation_space"]["grid"]
    assert grid["shape"] == shape
    sources = json.loads((store / "store.json").read_text())["sources"]
    rows = pq.read_table(store / "trials").to_pylist()
    assert len(rows) == 12
    for row in rows:
        coords = np.stack(np.unravel_index(np.array(row["observations"]), grid["shape"]), axis=-1) + grid["low"]
        raw_obs, raw_rewards = _replay_raw(env_id, row["seed"], row["actions"])
        assert len(raw_obs) == row["n_steps"]  # the raw world ended where the stored trial ended
        np.testing.assert_array_equal(coords, raw_obs)
        np.testing.assert_allclose(np.array([row[f"rewards_{s}"] for s in sources]).T, raw_rewards)


def test_schemas_readme_grid_snippets_decode_a_store(capsys, tmp_path):
    """The numpy and polars snippets of schemas/README.md ("Integer grids") give back the
    coordinates the raw world produced."""
    pol = write(tmp_path / "p.json", dive_policy(9))
    store = tmp_path / "s"
    code, _, err = run(capsys, "simulate", DST, "--policy", pol, "--trials", "6", "--store", store, "--seed", "11")
    assert code == 0, err
    text = (ROOT / "schemas" / "README.md").read_text()
    section = text[text.index("**Integer grids.**"):]
    blocks = [textwrap.dedent(b) for b in re.findall(r"```python\n(.*?)```", section, re.S)[:2]]
    assert len(blocks) == 2
    ns: dict = {}
    exec(blocks[0].replace('"STORE', f'"{store}'), ns)
    if importlib.util.find_spec("polars") is not None:
        exec(blocks[1].replace('"STORE', f'"{store}'), ns)
    rows = pq.read_table(store / "trials", columns=["trial_id", "seed", "actions"]).to_pylist()
    expected = np.concatenate([_replay_raw(DST, r["seed"], r["actions"])[0] for r in rows])
    np.testing.assert_array_equal(ns["coords"], expected)
    if "steps" in ns:
        got = ns["steps"].sort("trial_id", maintain_order=True)
        by_trial = {r["trial_id"]: _replay_raw(DST, r["seed"], r["actions"])[0] for r in rows}
        want = np.concatenate([by_trial[t] for t in dict.fromkeys(got["trial_id"].to_list())])
        np.testing.assert_array_equal(np.stack([got["x0"].to_numpy(), got["x1"].to_numpy()], axis=1), want)


# --------------------------------------------------------------------------- the benchmark
def test_benchmark_models_match_the_worlds_step_by_step():
    """finite_model_of (the benchmark's exact judge) agrees with the world's own step for
    every reachable state and action: deep-sea-treasure (deterministic) and
    resource-gathering (both outcomes of an enemy's draw, forced through np_random)."""
    from isreplay.worlds import make_env

    B = bench()
    for env_id in (DST, RG):
        env = make_env(env_id)
        model = B.finite_model_of(env)
        world = env.unwrapped
        names = model.state_names
        for i, name in enumerate(names[:-1]):
            state = tuple(int(v) for v in re.findall(r"-?\d+", name))
            for a in range(model.n_actions):
                outcomes = {}
                for u in (0.05, 0.5):  # below / above the enemies' 0.1
                    world.reset()
                    world.np_random = _FixedDraw(u)
                    if env_id == DST:
                        world.current_state = np.array(state, dtype=np.int32)
                    else:
                        world.current_pos = np.array(state[:2], dtype=np.int32)
                        world.has_gold, world.has_gem = state[2], state[3]
                    obs, r, terminated, _, _ = world.step(a)
                    j = "end" if terminated else str(tuple(int(v) for v in obs))
                    outcomes[j] = np.asarray(r, float)
                expect = {names[j]: model.rewards[i, a, j] for j in np.flatnonzero(model.transitions[i, a] > 0)}
                assert set(outcomes) == set(expect), (env_id, name, a)
                for j, r in outcomes.items():
                    np.testing.assert_allclose(expect[j], r, atol=1e-12)


class _FixedDraw:
    """A stand-in for ``np_random`` whose ``random()`` always returns ``u``."""

    def __init__(self, u: float):
        self.u = u

    def random(self, *args, **kwargs):
        return self.u


def test_benchmark_known_fronts_checked_exactly():
    """deep-sea-treasure's known front is the exact model's deterministic front, and
    resource-gathering's undiscounted front is the single point (0, 1, 1), which
    dominates every point of its pareto_front(gamma=1.0)."""
    from isreplay.exact import exact_returns
    from isreplay.worlds import make_env

    B = bench()
    env = make_env(DST)
    known = np.array(env.unwrapped.pareto_front(gamma=1.0))
    front = B.deterministic_front(B.finite_model_of(env))
    np.testing.assert_allclose(front[np.argsort(front[:, 0])], known[np.argsort(known[:, 0])], atol=1e-5)
    env = make_env(RG)
    model = B.finite_model_of(env)
    np.testing.assert_allclose(B.best_values(model), [0.0, 1.0, 1.0])
    safe = exact_returns(model, B.route_explorer(env, model, B.RG_ROUTES["both-safe"], 1.0))
    np.testing.assert_allclose(safe, [0.0, 1.0, 1.0], atol=1e-12)
    for q in env.unwrapped.pareto_front(gamma=1.0):
        assert np.all(safe >= q) and np.any(safe > q)


def test_benchmark_bounded_frontier_reaches_90_percent_of_the_known_hypervolume(tmp_path, capsys):
    """Issue 17's claim, at the --quick settings: the bounded frontier on deep-sea-treasure
    reaches >= 90 % of the known front's hypervolume at (0, -25), judged exactly."""
    B = bench()
    summary = B.main(["--quick", "--worlds", "dst", "--methods", "bounded", "--out", str(tmp_path), "--eval-trials", "20"])
    assert summary["claims"]["dst_bounded_hv_ratio_at_least_0.9"], summary["claims"]
    w = summary["worlds"][0]
    assert w["known_hv"] == pytest.approx(401.8) and w["hull_hv"] == pytest.approx(427.95)
    assert (tmp_path / "mo_gymnasium.png").exists() and (tmp_path / "mo_gymnasium.json").exists()
    assert "run time" in capsys.readouterr().out


def test_benchmark_file_does_not_shadow_the_package():
    """benchmarks/mo_gymnasium.py shares the package's name: with benchmarks/ on sys.path
    (as tests that import benchmarks put it) ``import mo_gymnasium`` still reaches the
    package, and the script itself runs."""
    code = (f"import sys; sys.path.insert(0, {str(BENCH.parent)!r}); import mo_gymnasium; "
            "import mo_gymnasium.envs; print(mo_gymnasium.__file__); print(hasattr(mo_gymnasium, 'make'))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    path, has_make = res.stdout.split()
    assert Path(path).resolve() != BENCH.resolve() and has_make == "True"
    res = subprocess.run([sys.executable, str(BENCH), "--help"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert res.returncode == 0 and "--quick" in res.stdout, res.stderr
