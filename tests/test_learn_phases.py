"""Learning in phases (issue 13): ``learn --joint`` learns each source's optimum on its
own first, then climbs jointly from their α-mixture (thesis §4.2, fig 4.1); bounded
``learn`` pushes the first unmet constraint while no stored policy meets them all, then
maximises subject to them (§4.3.1). Every trial is marked with its phase."""

from __future__ import annotations

import json

import numpy as np
import pytest

from isreplay.api import PolicyChooser, learn_in_env, store_info_for_env
from isreplay.cli import main
from isreplay.exact import exact_returns
from isreplay.learn import (MIN_PHASE_TRIALS, Phase, learn_phased, phase_spans, source_phase_trials,
                            source_phases)
from isreplay.multi import Bound, bounded_maximize, feasibility_phase, pushed_bound
from isreplay.policies import BoltzmannPolicy, TabularPolicy
from isreplay.simulate import Interrupted, run_trial
from isreplay.store import Store
from isreplay.worlds import finite_model, make_env

COOP = "isreplay/Cooperate-v0"
ROBOT = "isreplay/RobotCollision-v0"


def run(capsys, *args):
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in args])
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


def arm(a: int, floor: float = 1e-3) -> TabularPolicy:
    """Cooperate world: from C take arm ``a`` (0 left, 1 right, 2 lower), then go to its end and back."""
    p = np.full((7, 3), floor)
    p[0, a] = p[1:4, 2] = p[4:7, 0] = 1 - 2 * floor
    return TabularPolicy(p)


# --------------------------------------------------------------------------- the schedule
def test_source_phase_shares():
    """30 % of the trials for each of two sources (60 % split among the sources), at
    least MIN_PHASE_TRIALS, and never more than the run has room for."""
    assert source_phase_trials(150, 2) == 45 and source_phase_trials(200, 2) == 60
    assert source_phase_trials(300, 3) == 60
    assert source_phase_trials(20, 2) == MIN_PHASE_TRIALS == 10  # 6 raised to the minimum
    assert source_phase_trials(12, 2) == 6 and source_phase_trials(1, 2) == 1
    ph = source_phases(("a", "b"), 45)
    assert [(p.name, p.end, p.source, p.flat_sources) for p in ph] == [("a", 45, 0, (0,)), ("b", 90, 1, (1,))]
    with pytest.raises(ValueError, match="at least one source"):
        source_phase_trials(10, 0)


def test_phase_spans_group_consecutive_trials():
    class It:
        def __init__(self, k, ph):
            self.trial_number, self.phase = k, ph

    its = [It(1, "a"), It(2, "a"), It(3, "b"), It(4, "joint"), It(5, "joint")]
    assert phase_spans(its) == [{"phase": "a", "first_trial": 1, "last_trial": 2},
                                {"phase": "b", "first_trial": 3, "last_trial": 3},
                                {"phase": "joint", "first_trial": 4, "last_trial": 5}]


def test_joint_learning_runs_the_phases_in_order_with_the_documented_shares(tmp_path):
    """24 trials of two sources: 10 + 10 source trials (the minimum), then 4 joint ones;
    in a source phase each trial's estimate is that source's own greedy estimate."""
    res, sources = learn_in_env(COOP, tmp_path / "s", "tabular", 24, method="joint", weights=[0.5, 0.5], seed=3,
                                floor=1e-3)
    phases = [it.phase for it in res.iterations]
    assert phases == ["source1"] * 10 + ["source2"] * 10 + ["joint"] * 4
    d = res.to_dict(sources)
    assert d["phases"] == phases
    assert d["phase_spans"] == [{"phase": "source1", "first_trial": 1, "last_trial": 10},
                                {"phase": "source2", "first_trial": 11, "last_trial": 20},
                                {"phase": "joint", "first_trial": 21, "last_trial": 24}]
    assert [it.trial_number for it in res.iterations] == list(range(1, 25))
    assert res.best.to_spec()["class"] == "mixture"  # the joint climb's choice on the final store


def test_a_resumed_store_continues_in_its_phase(tmp_path):
    """Phase boundaries are trial counts of the store: a run stopped by Ctrl-C in the
    second source phase continues there, and the trials are those of one unbroken run."""
    kw = dict(method="joint", weights=[0.5, 0.5], seed=5, phase_trials=6, floor=1e-3)
    whole, _ = learn_in_env(COOP, tmp_path / "whole", "tabular", 20, **kw)

    def stop_at_9(it):
        if it.trial_number == 9:
            raise KeyboardInterrupt

    with pytest.raises(Interrupted) as exc:
        learn_in_env(COOP, tmp_path / "cut", "tabular", 20, progress=stop_at_9, **kw)
    assert (exc.value.kept, exc.value.total) == (9, 9)  # counted over the whole phased run
    rest, _ = learn_in_env(COOP, tmp_path / "cut", "tabular", 20, **kw)
    assert [it.phase for it in rest.iterations] == ["source2"] * 3 + ["joint"] * 8
    assert [it.phase for it in whole.iterations] == ["source1"] * 6 + ["source2"] * 6 + ["joint"] * 8
    np.testing.assert_array_equal(np.stack([it.returns for it in rest.iterations]),
                                  np.stack([it.returns for it in whole.iterations[9:]]))
    # a store already past the source phases starts (and stays) in the joint phase
    more, _ = learn_in_env(COOP, tmp_path / "cut", "tabular", 22, **kw)
    assert [it.phase for it in more.iterations] == ["joint", "joint"]


def test_cli_shows_and_lists_the_phases(capsys, tmp_path):
    s, out = tmp_path / "s", tmp_path / "p.json"
    code, _, err = run(capsys, "learn", COOP, "--store", s, "--policy-class", "tabular", "--joint", "--weights", "0.5,0.5",
                       "--trials", 7, "--phase-trials", 3, "--seed", 0, "--floor", 1e-3, "--out", out)
    assert code == 0, err
    lines = [ln for ln in err.splitlines() if ln.startswith("trial")]
    assert ["[source1]" in ln for ln in lines] == [True] * 3 + [False] * 4
    assert ["[source2]" in ln for ln in lines[3:]] == [True] * 3 + [False] and "[joint]" in lines[6]
    code, stdout, err = run(capsys, "learn", COOP, "--store", s, "--policy-class", "tabular", "--joint", "--weights",
                            "0.5,0.5", "--trials", 9, "--phase-trials", 3, "--seed", 0, "--floor", 1e-3, "--json")
    d = json.loads(stdout)
    assert code == 0 and d["phases"] == ["joint", "joint"] and d["n_new_trials"] == 2
    assert d["phase_spans"] == [{"phase": "joint", "first_trial": 8, "last_trial": 9}]
    # one source: no phases (null), nothing shown
    code, stdout, err = run(capsys, "learn", "isreplay/LeftRight-v0", "--store", tmp_path / "lr", "--policy-class",
                            "tabular", "--trials", 2, "--seed", 0, "--json")
    assert code == 0 and json.loads(stdout)["phases"] == [None, None] and "[" not in err
    # --phase-trials applies to joint or mixture learning only
    code, _, err = run(capsys, "learn", COOP, "--store", tmp_path / "x", "--policy-class", "tabular", "--maximize",
                       "source1", "--trials", 2, "--phase-trials", 3)
    assert code == 1 and "--phase-trials applies to joint or mixture learning" in err
    assert not (tmp_path / "x").exists()


def test_learn_phased_needs_a_phase(tmp_path):
    env = make_env(COOP)
    store = Store.create(tmp_path / "s", store_info_for_env(env, COOP, {}, None))
    with pytest.raises(ValueError, match="at least one phase"):
        learn_phased(env, store, TabularPolicy.uniform(7, 3), 3, [])
    res = learn_phased(env, store, TabularPolicy.uniform(7, 3), 3, [Phase("only", source=1)], seed=0)
    assert [it.phase for it in res.iterations] == ["only"] * 3 and res.best is not None


# --------------------------------------------------------------------------- bounded (§4.3.1)
def test_pushed_bound_is_the_first_unmet_one():
    srcs = ("a", "b", "c")
    bounds = [Bound.parse("b>=1"), Bound.parse("c<=0")]
    assert pushed_bound(bounds, [], srcs) == 0  # an empty store: push the first
    assert pushed_bound(bounds, [np.array([0, 2, 1.0])], srcs) == 1  # b met, c not
    assert pushed_bound(bounds, [np.array([0, 2, 1.0]), np.array([0, 0, -1.0])], srcs) == 1  # not together
    assert pushed_bound(bounds, [np.array([0, 2, 1.0]), np.array([0, 1, 0.0])], srcs) is None
    assert pushed_bound([], [], srcs) is None


@pytest.fixture
def left_store(tmp_path):
    """Cooperate trials of the left arm only: source 2 never pays, so no stored policy
    meets ``source2>=10`` and source 1 (the maximised one) is not flat."""
    env = make_env(COOP)
    store = Store.create(tmp_path / "left", store_info_for_env(env, COOP, {}, None))
    rng = np.random.default_rng(0)
    for k in range(4):
        store.append([run_trial(env, arm(0), rng, seed=k)], arm(0))
    return store


def test_bounded_learning_pushes_the_unmet_constraint_then_maximises(left_store):
    """While no stored policy meets source2>=10, the loop maximises source 2 (phase
    "push source2"); once one does, source 1 subject to it (phase "bounded")."""
    env, model = make_env(COOP), finite_model(make_env(COOP))
    template = TabularPolicy.uniform(7, 3)
    chooser = PolicyChooser(left_store.info, template, maximize="source1", constraints=["source2>=10"],
                            sampler=lambda rng: TabularPolicy.random(7, 3, rng), seed=0)
    assert feasibility_phase(left_store.load(), template, chooser.bounds) == 0
    res = learn_phased(env, left_store, template, 12, [Phase("bounded", choose=chooser, flat_sources=())], seed=0)
    phases = [it.phase for it in res.iterations]
    assert phases[0] == "push source2" and "bounded" in phases, phases
    first = phases.index("bounded")
    assert set(phases[:first]) == {"push source2"} and set(phases[first:]) == {"bounded"}
    # source 2 is flat at first (the left arm earns none): one random policy, then
    # pushed trials chosen by the search, each reporting source 2's estimate
    its = res.iterations
    assert its[0].estimate is None and its[0].returns[1] > 0
    assert all(it.estimate is not None for it in its[1:])
    assert first >= 2
    for k, it in enumerate(its[1:first], start=1):  # source 2 pushed to the best the store shows
        assert it.estimate >= max(i.returns[1] for i in its[:k]) - 0.01, (k, it.estimate)
    final = exact_returns(model, res.best)
    assert final[1] > 5 and final[0] > 15, final  # the left arm alone: (28, 0)


def test_bounded_learning_from_an_empty_store_pushes_first(tmp_path):
    """From an empty store the first trial is in phase "push collisions"; the loop does
    not draw random policies while the maximised source (goal) is flat if the pushed
    one (collisions) is not: it pushes (trials with an estimate)."""
    res, sources = learn_in_env(ROBOT, tmp_path / "r", "boltzmann", 6, maximize="goal",
                                constraints=["collisions>=-0.5"], seed=0)
    its = res.iterations
    assert its[0].phase == "push collisions" and its[0].returns[1] < -0.5  # the uniform first trial collides
    assert {it.phase for it in its} <= {"push collisions", "bounded"}
    for k, it in enumerate(its[1:], start=1):
        if it.phase == "push collisions" and len({float(i.returns[1]) for i in its[:k]}) > 1:
            assert it.estimate is not None, k  # searched, not drawn at random
    d = res.to_dict(sources)
    assert d["phases"][0] == "push collisions" and len(d["phases"]) == 6


def test_pushing_is_searched_not_random_while_the_maximised_source_is_flat(tmp_path):
    """Regression (issue 13): the loop drew random policies while goal (the maximised
    source) was flat, though collisions (unmet) could be pushed. A store of two
    colliding trials with different counts and no goal: the next trial is pushed."""
    env = make_env(ROBOT)
    store = Store.create(tmp_path / "s", store_info_for_env(env, ROBOT, {}, None))
    rng = np.random.default_rng(1)
    left = BoltzmannPolicy([3.0, 0, 0, 0, 0, 0], "robot", 20)
    kept = 0
    while kept < 2:
        t = run_trial(env, left, rng, seed=int(rng.integers(1e9)))
        if t.returns[0] == 0 and t.returns[1] < -0.5 and (kept == 0 or t.returns[1] != first):
            store.append([t], left)
            first, kept = t.returns[1], kept + 1
    template = BoltzmannPolicy.zeros("robot", 20)
    chooser = PolicyChooser(store.info, template, maximize="goal", constraints=["collisions>=-0.5"],
                            sampler=lambda r: BoltzmannPolicy.random("robot", r, 20), seed=0)
    res = learn_phased(env, store, template, 3, [Phase("bounded", choose=chooser, flat_sources=())], seed=0)
    (it,) = res.iterations
    assert it.phase == "push collisions" and it.estimate is not None


def test_bounded_search_starts_on_the_edge_of_the_feasible_region(tmp_path):
    """Robot store: 8 trials of a safe policy (mostly right) and 6 of always-down (goal,
    and collisions). The best feasible sample's goal estimate is ~1e-19 with a vanishing
    gradient, so an ascent from it stops at once; starting on the feasible edge towards
    the goal policies (multi.boundary_start) finds a policy estimated to reach the goal."""
    env = make_env(ROBOT)
    store = Store.create(tmp_path / "s", store_info_for_env(env, ROBOT, {}, None))
    rng = np.random.default_rng(0)
    safe = BoltzmannPolicy([0, 0, 0, 2, 0, 0], "robot", 20)
    down = BoltzmannPolicy([-20, 0, 0, -20, 0, 0], "robot", 20)
    for p, n in ((safe, 8), (down, 6)):
        for _ in range(n):
            store.append([run_trial(env, p, rng, seed=int(rng.integers(1e9)))], p)
    r = bounded_maximize(store.load(), BoltzmannPolicy.zeros("robot", 20), np.array([1.0, 0.0]),
                         [Bound.parse("collisions>=-0.5")])
    assert r.feasible and r.details == {"pushing": None}
    assert r.estimate.sources["goal"].value > 0.5, r.estimate.sources["goal"].value  # 1.3e-19 before


# --------------------------------------------------------------------------- the figures
def test_joint_from_an_empty_store_beats_the_mixture(tmp_path):
    """Seed 0, 40 trials (12 + 12 source trials, then 16 joint) with --floor 1e-3 (a quick
    climb): exactly better than the 50/50 mixture of the arms, (14, 14), on both sources
    (before the phases, 200 trials ended at exactly (13.96, 13.96))."""
    out = tmp_path / "p.json"
    learn_in_env(COOP, tmp_path / "s", "tabular", 40, method="joint", weights=[0.5, 0.5], seed=0, out=out,
                 floor=1e-3)
    from isreplay.policies import load_policy

    got = exact_returns(finite_model(make_env(COOP)), load_policy(out))
    assert np.all(got > 14.5), got


def test_source_phases_do_not_depend_on_the_weights_or_the_method(tmp_path):
    """What fig4_3_cooperate.py relies on to share them per seed: runs that differ in
    weights or method make the same source-phase trials, and a run continued from a
    copy of those trials makes the same trials as one from an empty store."""
    import shutil

    a, _ = learn_in_env(COOP, tmp_path / "a", "tabular", 10, method="joint", weights=[0.3, 0.7], seed=2,
                        phase_trials=4, floor=1e-3)
    b, _ = learn_in_env(COOP, tmp_path / "b", "tabular", 9, method="mixture", weights=[0.8, 0.2], seed=2,
                        phase_trials=4, floor=1e-3)
    ra, rb = (np.stack([it.returns for it in r.iterations]) for r in (a, b))
    np.testing.assert_array_equal(ra[:8], rb[:8])
    assert [it.phase for it in b.iterations] == ["source1"] * 4 + ["source2"] * 4 + ["mixture"]
    shutil.copytree(tmp_path / "b", tmp_path / "c")
    Store.open(tmp_path / "c")  # a valid store
    c, _ = learn_in_env(COOP, tmp_path / "c", "tabular", 10, method="joint", weights=[0.3, 0.7], seed=2,
                        phase_trials=4, floor=1e-3)
    assert [it.trial_number for it in c.iterations] == [10]  # the 9th trial (mixture) stays; one joint trial


@pytest.mark.slow
def test_joint_from_an_empty_store_reaches_18_on_both_sources_on_4_of_5_seeds(tmp_path):
    """Issue 13's must-show: ``learn isreplay/Cooperate-v0 --policy-class tabular --joint
    --weights 0.5,0.5 --trials 150`` from an empty store reaches, exactly, ≥ 18 on both
    sources for at least 4 of seeds 0–4 (≈ 2–5 min a seed). Measured: (19.85, 17.83),
    (20.16, 18.98), (19.57, 19.57), (20.03, 19.29), (19.80, 19.63)."""
    from isreplay.policies import load_policy

    model = finite_model(make_env(COOP))
    got = []
    for seed in range(5):
        out = tmp_path / f"p{seed}.json"
        learn_in_env(COOP, tmp_path / f"s{seed}", "tabular", 150, method="joint", weights=[0.5, 0.5], seed=seed,
                     out=out)
        got.append(exact_returns(model, load_policy(out)))
    assert sum(min(g) >= 18 for g in got) >= 4, np.round(got, 2).tolist()


def test_joint_learning_explores_with_the_joint_floor_by_default(tmp_path):
    """Without --floor, joint and mixture learning search (and run) policies whose
    probabilities are at least JOINT_FLOOR = 0.02; --floor overrides it; one source keeps 1e-3."""
    from isreplay.learn import JOINT_FLOOR
    from isreplay.policies import load_policy

    out = tmp_path / "p.json"
    res, _ = learn_in_env(COOP, tmp_path / "s", "tabular", 5, method="joint", weights=[0.5, 0.5], seed=0,
                          phase_trials=2, out=out)
    searched = [it.policy for it in res.iterations if it.estimate is not None]
    assert searched and JOINT_FLOOR == 0.02
    for p in searched + list(load_policy(out).components):
        assert p.params.min() >= JOINT_FLOOR - 1e-9, p.params.min()
    res, _ = learn_in_env(COOP, tmp_path / "t", "tabular", 5, method="joint", weights=[0.5, 0.5], seed=0,
                          phase_trials=2, floor=1e-3)
    assert min(it.policy.params.min() for it in res.iterations if it.estimate is not None) < 0.01


def test_joint_learning_under_a_constraint_bounds_each_source_phase(tmp_path):
    """--joint with --constraint: each source alone is itself bounded maximisation
    (§4.3.1: it pushes the constraint first where no stored policy meets it)."""
    res, sources = learn_in_env(COOP, tmp_path / "s", "tabular", 8, method="joint", weights=[0.5, 0.5], seed=1,
                                phase_trials=3, constraints=["source2>=30"], floor=1e-3)
    phases = [it.phase for it in res.iterations]
    assert phases[:6] == ["push source2"] * 6 and phases[6:] == ["joint"] * 2  # 30 is out of reach: always pushed
    assert res.to_dict(sources)["phase_spans"][0] == {"phase": "push source2", "first_trial": 1, "last_trial": 6}


def test_a_bounded_search_that_ends_on_the_lowest_return_explores(tmp_path):
    """Regression (issue 13, robot seed 0): after three trials, (goal, collisions) =
    (4, -3), (0, 0), (0, -5), the bounded search ends on a feasible policy whose goal
    estimate is the lowest stored goal (0): the one trial that reached the goal weighs
    nothing there, and the loop reran such a right-going policy to the end (goal 0.00
    after 300 trials). The chooser runs a random policy instead, with no estimate; for
    the final choice (``explore_below`` reached) it does not."""
    res, _ = learn_in_env(ROBOT, tmp_path / "r", "boltzmann", 3, maximize="goal",
                          constraints=["collisions>=-0.5"], seed=0)
    store = Store.open(tmp_path / "r")
    data = store.load()
    goal = data.batch.returns[:, 0]
    assert goal.max() > 0 and data.batch.returns[:, 1].max() >= -0.5  # a goal trial; a feasible one

    def chooser():
        return PolicyChooser(store.info, BoltzmannPolicy.zeros("robot", 20), maximize="goal",
                             constraints=["collisions>=-0.5"],
                             sampler=lambda r: BoltzmannPolicy.random("robot", r, 20), seed=0)

    found = chooser().run(data)  # what the search alone gives
    assert found.feasible and found.estimate.sources["goal"].value <= goal.min() + 1e-6 * goal.max()
    drawn = BoltzmannPolicy.random("robot", np.random.default_rng(0 * 1_000_003 + 3), 20)
    policy, est, ssq, _ = chooser()(data)
    assert est is None and ssq is None and np.array_equal(policy.params, drawn.params)
    final = chooser()
    final.explore_below = data.n_trials
    policy, est, _, _ = final(data)
    assert est is not None and np.array_equal(policy.params, found.policy.params)
    # and in the loop: the fourth trial is that random policy, marked by its missing estimate
    res, _ = learn_in_env(ROBOT, tmp_path / "r", "boltzmann", 4, maximize="goal",
                          constraints=["collisions>=-0.5"], seed=0)
    (it,) = res.iterations
    assert it.phase == "bounded" and it.estimate is None and np.array_equal(it.policy.params, drawn.params)
    assert it.random and res.to_dict(("goal", "collisions"))["random_trials"] == [4]


def test_the_cli_marks_random_trials_and_reports_each_constraint(capsys, tmp_path):
    """`learn --constraint` shows the random trials as such, and for the policy --out
    writes each constraint's estimate, standard error and margin, with a note where the
    margin is under 2 standard errors (a bounded search ends on its bound)."""
    args = ["learn", ROBOT, "--store", tmp_path / "r", "--policy-class", "boltzmann", "--maximize", "goal",
            "--constraint", "collisions>=-0.5", "--trials", 4, "--seed", 0]
    code, out, err = run(capsys, *args)
    assert code == 0
    lines = err.splitlines()
    assert lines[3].startswith("trial     4/4  [bounded]") and lines[3].endswith("(random: the estimate gives no direction)")
    # trial 1 runs the uniform start; trial 2 is drawn while collisions (pushed) are flat; trial 3 is searched
    assert ["random" in line for line in lines[:3]] == [False, True, False], lines[:3]
    code, out, _ = run(capsys, *args[:-3], 5, "--seed", 0, "--json")
    d = json.loads(out)
    (c,) = d["best_constraints"]
    assert c["constraint"] == "collisions>=-0.5" and c["met"] is (c["margin"] >= 0)
    assert c["margin"] == pytest.approx(c["estimate"] + 0.5) and c["margin_stderrs"] == pytest.approx(c["margin"] / c["stderr"])
    code, out, err = run(capsys, *args[:-3], 6, "--seed", 0)
    c_line = next(line for line in out.splitlines() if line.startswith("  constraint collisions>=-0.5: estimate "))
    assert " ± " in c_line and "standard errors" in c_line and c_line.endswith(("(met)", "(NOT met)")), c_line


def test_estimate_support_reports_each_constraint_by_its_margin_in_standard_errors(tmp_path):
    """Trials of the uniform robot policy, judged for that policy: every weight is 1, so
    the estimate is the mean stored return (eq. 2.2). A bound met by half a standard
    error gets a note, one met by three does not, one broken gets a note."""
    from isreplay.api import estimate_support
    from isreplay.estimators import MixtureEstimator

    env = make_env(ROBOT)
    store = Store.create(tmp_path / "s", store_info_for_env(env, ROBOT, {}, None))
    uniform = BoltzmannPolicy.zeros("robot", 20)
    rng = np.random.default_rng(5)
    store.append([run_trial(env, uniform, rng, seed=int(rng.integers(1e9))) for _ in range(30)], uniform)
    r = store.load().batch.returns
    g, c = r.mean(axis=0)
    est = MixtureEstimator(True).estimate(uniform, store.load()).sources
    se_g, se_c = est["goal"].stderr, est["collisions"].stderr
    assert est["goal"].value == pytest.approx(g) and est["collisions"].value == pytest.approx(c) and se_g > 0 < se_c
    bounds = [f"collisions>={float(c - 0.5 * se_c)!r}", f"goal<={float(g + 3 * se_g)!r}", f"goal>={float(g + 1)!r}"]
    out = estimate_support(store, uniform, True, bounds)
    rows = out["constraints"]
    assert [x["constraint"] for x in rows] == [str(Bound.parse(b)) for b in bounds]
    assert [x["met"] for x in rows] == [True, True, False]
    assert [x["margin_stderrs"] for x in rows] == pytest.approx([0.5, 3.0, -1 / se_g])
    assert rows[0]["estimate"] == pytest.approx(c) and rows[0]["stderr"] == pytest.approx(se_c)
    notes = [n for n in out["notes"] if n.startswith("constraint ")]
    assert len(notes) == 2
    assert notes[0].startswith(f"constraint {rows[0]['constraint']}: met by the estimate") and "less than 2 standard errors" in notes[0]
    assert notes[1].startswith(f"constraint {rows[2]['constraint']}: not met by the estimate")
    assert "constraints" not in estimate_support(store, uniform, True)
