"""The ``isreplay`` command line: a thin adapter over the library.

Each command parses its options, calls one library function and prints the result
(``--json`` for machines: strict JSON, where a number that does not exist is
``null``). Library errors and OSErrors (a read-only or full disk) become one line on
stderr and exit status 1; usage errors exit with 2; Ctrl-C prints one line saying what
was kept and exits with 130; nothing prints a traceback.
"""

from __future__ import annotations

import json
import math
import sys
from contextlib import contextmanager
from enum import Enum
from pathlib import Path
from typing import Annotated, Any, Optional

import numpy as np
import typer

from isreplay.errors import IsReplayError

app = typer.Typer(
    name="isreplay",
    help="Importance-sampling policy evaluation and improvement from logged trial histories (Shelton 2001).",
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)

JsonFlag = Annotated[bool, typer.Option("--json", help="Print the result as JSON on stdout.")]
EnvKwargs = Annotated[
    Optional[str], typer.Option("--env-kwargs", help='Keyword arguments for the environment, as a JSON object, e.g. \'{"horizon": 5}\'.')
]
ExternalMemoryOpt = Annotated[
    Optional[int],
    typer.Option("--external-memory", min=1, help="Wrap the world with K external memory states (thesis §3.1.4)."),
]


class GridMode(str, Enum):
    discrete = "discrete"
    box = "box"


GridOpt = Annotated[GridMode, typer.Option(
    "--grid", help="How to read an integer-grid observation (an integer Box with finite bounds, MultiDiscrete): "
                   "discrete (default), one row-major index for tabular, factored and fsc policies, with the shape "
                   "in store.json; or box, the world's own coordinates, for --policy-class boltzmann --features linear.")]
#: Seeds are stored as 64-bit signed integers (the trials' ``seed`` column).
SEED_MAX = 2**63 - 1


def _seed_option(help: str):
    return typer.Option("--seed", min=0, max=SEED_MAX, help=help + " (0 to 2^63 - 1).")


class EstimatorName(str, Enum):
    normalized = "normalized"
    unnormalized = "unnormalized"


class EstimateName(str, Enum):
    """The estimators of ``estimate``: eqs. 2.1/2.2 and their per-decision forms (per-step
    rewards). ``optimize`` and ``learn`` take normalized or unnormalized; one-source
    greedy ``learn`` with normalized searches on the per-decision normalised form
    (:data:`isreplay.learn.PER_DECISION`)."""

    normalized = "normalized"
    unnormalized = "unnormalized"
    per_decision_normalized = "per-decision-normalized"
    per_decision_unnormalized = "per-decision-unnormalized"


# --------------------------------------------------------------------------- helpers
def _print_json(obj: Any) -> None:
    """Strict JSON on stdout: a value that is not a finite number (an undefined
    estimate, the mean of no returns) is ``null``; ``allow_nan=False`` makes any NaN or
    Infinity that slipped past :func:`_finite_or_null` an error, never output."""
    typer.echo(json.dumps(_finite_or_null(obj), indent=2, default=_json_default, allow_nan=False))


def _finite_or_null(o: Any) -> Any:
    """``o`` with every non-finite float (NaN, ±inf), NumPy scalar or array included,
    replaced by ``None``."""
    if isinstance(o, np.ndarray):
        o = o.tolist()
    elif isinstance(o, np.generic):
        o = o.item()
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite_or_null(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite_or_null(v) for v in o]
    return o


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return _finite_or_null(o.item())
    if isinstance(o, np.ndarray):
        return _finite_or_null(o.tolist())
    raise TypeError(f"cannot serialise {type(o).__name__}")


def _parse_env_kwargs(text: str | None) -> dict:
    if not text:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise typer.BadParameter(f"not valid JSON ({e.msg})", param_hint="--env-kwargs") from None
    if not isinstance(value, dict):
        raise typer.BadParameter("must be a JSON object", param_hint="--env-kwargs")
    return value


class _Progress:
    """``progress(k)`` for k trials done: moves the bar and remembers k (``done``)."""

    def __init__(self, bar):
        self.bar, self.done = bar, 0

    def __call__(self, k: int) -> None:
        self.done = k
        self.bar.update(k - self.bar.pos)


@contextmanager
def _trial_progress(n: int, quiet: bool):
    """A progress bar on stderr (only on a terminal); yields a :class:`_Progress`."""
    with typer.progressbar(length=n, label="trials", file=sys.stderr, hidden=quiet or not sys.stderr.isatty()) as bar:
        yield _Progress(bar)


def _fmt(x: float | None, spec: str = ".6g") -> str:
    """A number for the text output; an undefined one (None or NaN) is "undefined"."""
    if x is None or np.isnan(x):
        return format("undefined", _width(spec))
    return format(x, spec) if np.isfinite(x) else format(str(float(x)), _width(spec))


def _width(spec: str) -> str:
    """The alignment and width part of a format spec (``'>14.4g'`` gives ``'>14'``)."""
    return spec.split(".")[0].rstrip("g")


def _check_seed(seed: int | None, n_trials: int, stride: int, command: str) -> None:
    """Usage error unless every trial seed the command derives from ``--seed`` fits the
    store's 64-bit ``seed`` column (trial k gets seed·stride + k)."""
    if seed is None:
        return
    top = (SEED_MAX - (n_trials - 1)) // stride
    if seed > top:
        how = "S + k" if stride == 1 else f"S·{stride} + k"
        raise typer.BadParameter(
            f"{command} gives trial k the seed {how}, which must fit in 64 bits: with --trials {n_trials} "
            f"the seed can be at most {top}, got {seed}",
            param_hint="--seed",
        )


def _interrupted(message: str) -> None:
    """One line on stderr for Ctrl-C, then exit status 130."""
    typer.echo(f"isreplay: interrupted: {message}", err=True)
    raise typer.Exit(code=130)


@contextmanager
def _counting_interrupts(store: Path, suffix: str = ""):
    """Ctrl-C while a command appends to ``store``: one line with the trials this run
    kept and the store's total. :class:`~isreplay.simulate.Interrupted` carries the
    counts; a Ctrl-C outside the trial loop (opening the store, writing ``--out``) is
    counted against the store as it was when the command started."""
    from isreplay.learn import stored_trial_count
    from isreplay.simulate import Interrupted

    first = stored_trial_count(store)
    try:
        yield
    except Interrupted as e:
        _interrupted(e.kept_message() + suffix)
    except KeyboardInterrupt:
        total = stored_trial_count(store)
        kept = None if first is None or total is None else total - first
        _interrupted(Interrupted(store, kept or 0, total).kept_message() + suffix)


# --------------------------------------------------------------------------- commands
@app.command()
def envs(
    all_: Annotated[bool, typer.Option("--all", help="Every world registered with Gymnasium by the installed packages "
                                                      "(MO-Gymnasium's included), as you would type its id.")] = False,
    as_json: JsonFlag = False,
) -> None:
    """List the worlds: isreplay's own, or with --all every registered Gymnasium id."""
    from isreplay.worlds import registered_worlds

    rows = registered_worlds(all=all_)
    if as_json:
        _print_json({"worlds": rows})
        return
    width = max(len(r["id"]) for r in rows)
    for r in rows:
        typer.echo(f"{r['id']:<{width}}  {r['description']}")


class SimulateMethod(str, Enum):
    auto = "auto"
    vectorized = "vectorized"
    env = "env"


@app.command()
def simulate(
    env: Annotated[str, typer.Argument(help="A registered Gymnasium id (e.g. isreplay/LeftRight-v0) or module:callable.")],
    policy: Annotated[Path, typer.Option("--policy", help="Behaviour policy spec (JSON file).")],
    trials: Annotated[int, typer.Option("--trials", min=1, help="Number of trials to run.")],
    store: Annotated[Path, typer.Option("--store", help="Store directory (created if needed).")],
    seed: Annotated[Optional[int], _seed_option("Seed for the world and the policy; trial k uses S + k")] = None,
    env_kwargs: EnvKwargs = None,
    external_memory: ExternalMemoryOpt = None,
    grid: GridOpt = GridMode.discrete,
    method: Annotated[SimulateMethod, typer.Option(
        "--method", help="auto (default): all trials at once where the world and policy allow (isreplay's finite "
                         "worlds, the robot, the market worlds, FrozenLake/CliffWalking/Taxi under a time limit; tabular, fsc, boltzmann, "
                         "factored policies and mixtures), in files of about 4 million steps, else one by one through "
                         "env.step; env: always one by one; vectorized: all at once or an error. The trials for a seed are the "
                         "same either way, except in the toy-text worlds, whose trials end early: there the "
                         "vectorised trials differ from env's (same distribution).")] = SimulateMethod.auto,
    as_json: JsonFlag = False,
) -> None:
    """Run a policy in a world and append its trials to a store."""
    from isreplay.api import simulate_to_store

    kwargs = _parse_env_kwargs(env_kwargs)
    _check_seed(seed, trials, 1, "simulate")
    with _counting_interrupts(store), _trial_progress(trials, quiet=as_json) as progress:
        result = simulate_to_store(
            env, policy, trials, store, seed=seed, env_kwargs=kwargs, external_memory=external_memory,
            progress=progress, grid=grid.value, method=method.value,
        )
    if as_json:
        _print_json(result)
        return
    typer.echo(f"appended {result['n_appended']} trials of policy {result['policy_id']} to {store} ({result['method']})")
    for s, v in result["mean_return"].items():
        typer.echo(f"  mean return {s}: {_fmt(v)}")


@app.command()
def info(
    store: Annotated[Path, typer.Argument(help="Store directory.")],
    as_json: JsonFlag = False,
) -> None:
    """Summarise a store: trials, policies, sources and returns."""
    from isreplay.api import store_summary

    summary = store_summary(store)
    if as_json:
        _print_json(summary)
        return
    w = summary["world"]
    typer.echo(f"store      {store}  (schema version {summary['schema_version']})")
    typer.echo(f"world      {w['id'] if w else 'unknown'}" + (f"  kwargs {w['kwargs']}" if w and w["kwargs"] else ""))
    typer.echo(f"trials     {summary['n_trials']}  (steps per trial {summary['steps']['min']}-{summary['steps']['max']})")
    typer.echo(f"policies   {summary['n_policies']}  ({summary['n_policies_without_spec']} known only by logged propensities)")
    typer.echo(f"sources    {', '.join(summary['sources'])}")
    for s, r in summary["returns"].items():
        typer.echo(f"  return {s}: mean {_fmt(r['mean'])}  std {_fmt(r['std'])}  min {_fmt(r['min'])}  max {_fmt(r['max'])}")


@app.command()
def validate(
    store: Annotated[Path, typer.Argument(help="Store directory.")],
    as_json: JsonFlag = False,
) -> None:
    """Check every file of a store; exit 0 only if all is valid."""
    from isreplay.store import Store

    s = Store.open(store)
    problems = s.validate()
    try:
        counts = {"n_trial_files": len(s.trial_files()), "n_policy_files": len(s.policy_files())}
    except IsReplayError:  # a listing that validate already reported (e.g. a symbolic link)
        counts = {"n_trial_files": None, "n_policy_files": None}
    if as_json:
        _print_json({"store": str(store), "valid": not problems, "problems": problems, **counts})
    elif problems:
        for p in problems:
            typer.echo(p, err=True)
    else:
        typer.echo(f"{store}: valid ({counts['n_trial_files']} trial files, {counts['n_policy_files']} policy files)")
    if problems:
        raise typer.Exit(code=1)


class CIMethod(str, Enum):
    bootstrap = "bootstrap"
    m_out_of_n = "m-out-of-n"
    percentile = "percentile"
    studentized = "studentized"
    bca = "bca"
    bernstein = "bernstein"
    hcope = "hcope"
    normal = "normal"


def _check_level(value: float | None) -> float | None:
    if value is not None and not 0.0 < value < 1.0:
        raise typer.BadParameter(f"must be a level between 0 and 1 (e.g. 0.95), got {value:g}")
    return value


CIOpt = Annotated[Optional[float], typer.Option(
    "--ci", callback=_check_level, metavar="LEVEL",
    help="Add a confidence interval at this level (e.g. 0.95) to every source: ci_low/ci_high/ci_method in --json, "
         "[low, high] beside the value in the text.")]
CIMethodOpt = Annotated[CIMethod, typer.Option(
    "--ci-method",
    help="bootstrap (default: m-out-of-n, which covered best in benchmarks/ci_coverage.py): trials resampled "
         "with the mixture denominators recomputed from each resample's behaviour-policy counts; m-out-of-n: the "
         "studentized bootstrap on resamples of n^0.8 trials, which keeps the skew heavy-tailed weights give the "
         "estimate; percentile, studentized, bca: those bootstrap intervals on resamples of n; normal: estimate "
         "± z·stderr. All of these are approximate, and say when they are unreliable (low ESS, weight "
         "concentration, Pareto k̂ of the weights' tail > 0.7). hcope: the "
         "high-confidence LOWER bound of Thomas et al. (AAAI 2015) on truncated importance-weighted returns "
         "(truncation chosen on a 5% split; ci_high is null); bernstein: two-sided empirical-Bernstein bounds on "
         "truncated weights. hcope and bernstein assume every return lies in the return range (--return-range) "
         "and that the behaviour policies cover the target; they hold for independent trials whatever the "
         "weights' tail, and are wide.")]
ReturnRangeOpt = Annotated[Optional[str], typer.Option(
    "--return-range", metavar="LOW:HIGH",
    help="Every return lies in [LOW, HIGH] (for --ci-method hcope/bernstein and the safety test). Default: the "
         "world's reward_space bounds x its horizon, [min(0, low·T), max(0, high·T)], when the store names a world "
         "that declares them; else the stored returns' min and max (a note says so: an assumption).")]


def _return_range(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    try:
        lo, hi = (float(v) for v in text.split(":"))
    except ValueError:
        raise typer.BadParameter(f"must be LOW:HIGH, got {text!r}", param_hint="--return-range") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise typer.BadParameter(f"must be finite with LOW < HIGH, got {text!r}", param_hint="--return-range")
    return lo, hi


def _ci_text(s: dict, ci: dict | None = None) -> str:
    """``  [low, high]`` (or ``[>= low]`` for a lower bound) when the source has an
    interval, marked ``(unreliable)`` when the interval's notes say why."""
    if "ci_method" not in s:
        return ""
    mark = " (unreliable)" if ci is not None and not ci.get("reliable", True) else ""
    if s["ci_high"] is None and s["ci_low"] is not None:
        return f"  [>= {_fmt(s['ci_low'])}]{mark}"
    return f"  [{_fmt(s['ci_low'])}, {_fmt(s['ci_high'])}]{mark}"


class EngineName(str, Enum):
    local = "local"
    dask = "dask"


def _check_size(value: str | None) -> str | None:
    if value is not None:
        from isreplay.engine import parse_size

        try:
            parse_size(value)
        except ValueError as e:
            raise typer.BadParameter(str(e)) from None
    return value


EngineOpt = Annotated[EngineName, typer.Option(
    "--engine", help="local (default): in this process, loading the store when its size estimate is within "
                     "--memory-limit, else streaming it one batch of trials at a time (the same numbers); dask: the "
                     "same partial sums as a map-reduce over the store's files on a Dask cluster (--scheduler, or a "
                     "LocalCluster of 2 workers); needs pip install 'isreplay[dask]'.")]
SchedulerOpt = Annotated[Optional[str], typer.Option(
    "--scheduler", metavar="ADDRESS", help="The Dask scheduler for --engine dask, e.g. tcp://host:8786 (default: a "
                                           "LocalCluster started for the command).")]
MemoryLimitOpt = Annotated[Optional[str], typer.Option(
    "--memory-limit", metavar="SIZE", callback=_check_size,
    help="Load the store when its trials need at most this much memory (e.g. 2GiB, 500MB), else stream it "
         "(default: half of the machine's memory; --engine local). The output says which (engine, mode).")]


def _plan(store: Path, engine: EngineName, scheduler: str | None, memory_limit: str | None):
    from isreplay.api import plan_for_store

    return plan_for_store(store, engine.value, scheduler, memory_limit)


def _with_plan(d: dict, plan) -> dict:
    """``d`` with how it was computed: ``engine``, ``mode`` and the plan's details."""
    d["engine"], d["mode"], d["execution"] = plan.engine, plan.mode, plan.to_dict()
    return d


@app.command()
def estimate(
    store: Annotated[Path, typer.Argument(help="Store directory.")],
    target: Annotated[Path, typer.Option("--target", help="Target policy spec (JSON file).")],
    estimator: Annotated[
        EstimateName, typer.Option("--estimator", help="normalized (thesis eq. 2.2) or unnormalized (eq. 2.1); "
                                   "per-decision-normalized / per-decision-unnormalized weight each step's reward "
                                   "by its prefix's mixture weight (needs every trial's behaviour spec).")
    ] = EstimateName.normalized,
    allow_support_violations: Annotated[bool, typer.Option(
        "--allow-support-violations",
        help="Print the estimate and exit 0 even when the target can take actions no behaviour policy could take "
             "(the estimate is then biased, and the notes say so). Without it such an estimate is refused: "
             "exit 1.")] = False,
    ci: CIOpt = None,
    ci_method: CIMethodOpt = CIMethod.bootstrap,
    return_range: ReturnRangeOpt = None,
    engine: EngineOpt = EngineName.local,
    scheduler: SchedulerOpt = None,
    memory_limit: MemoryLimitOpt = None,
    as_json: JsonFlag = False,
) -> None:
    """Estimate a target policy's return on every reward source from a store.

    Refused (exit 1) when the number does not exist (every importance weight is zero) or
    when the data cannot support it (a support violation, unless --allow-support-violations).
    """
    from isreplay.api import estimate_from_store

    plan = _plan(store, engine, scheduler, memory_limit)
    est = estimate_from_store(store, target, normalized=estimator in (EstimateName.normalized, EstimateName.per_decision_normalized),
                              per_decision=estimator.value.startswith("per-decision"),
                              ci=ci, ci_method=ci_method.value, return_range=_return_range(return_range), plan=plan)
    d = _with_plan(est.to_dict(), plan)
    refuse = bool(est.support_violations) and not allow_support_violations and not est.degenerate
    if as_json:
        _print_json(d)
    elif refuse:
        for note in d["notes"]:
            typer.echo(f"note: {note}", err=True)
    else:
        typer.echo(f"{d['estimator']} importance-sampling estimate from {d['n_trials']} trials"
                   + (f"; {d['ci']['level']:g} interval by {d['ci']['method']}" if "ci" in d else ""))
        for name, s in d["sources"].items():
            typer.echo(
                f"  {name}: {_fmt(s['value'])} ± {_fmt(s['stderr'])}{_ci_text(s, d.get('ci'))}   ESS {_fmt(s['ess'])}   Σw̃² {_fmt(s['sum_sq_weights'])}"
            )
        typer.echo(plan.describe())
        for note in d["notes"]:
            typer.echo(f"note: {note}", err=True)
    if est.degenerate:  # the number asked for does not exist: say so, and fail
        typer.echo("isreplay: error: the estimate is undefined: every importance weight is zero "
                   "(the target cannot have produced any logged trial)", err=True)
        raise typer.Exit(code=1)
    if refuse:  # the data cannot support the number: refuse it
        shown = "; ".join(est.support_violations[:3]) + ("; ..." if len(est.support_violations) > 3 else "")
        typer.echo(f"isreplay: error: support violation: the target can take actions no behaviour policy with "
                   f"trials could take ({shown}), so any estimate from this store is biased; "
                   "pass --allow-support-violations to see it anyway", err=True)
        raise typer.Exit(code=1)


@app.command()
def exact(
    env: Annotated[str, typer.Argument(help="A finite world id, e.g. isreplay/LeftRight-v0.")],
    policy: Annotated[Path, typer.Option("--policy", help="Policy spec (JSON file).")],
    env_kwargs: EnvKwargs = None,
    external_memory: ExternalMemoryOpt = None,
    grid: GridOpt = GridMode.discrete,
    as_json: JsonFlag = False,
) -> None:
    """Exact expected return of a policy on a finite world (Markov-chain propagation)."""
    from isreplay.api import exact_for_env

    result = exact_for_env(env, policy, env_kwargs=_parse_env_kwargs(env_kwargs), external_memory=external_memory,
                           grid=grid.value)
    if as_json:
        _print_json(result)
        return
    for name, s in result["sources"].items():
        typer.echo(f"{name}: {_fmt(s['value'], '.6f')}")
    for key, value in (result.get("details") or {}).items():  # e.g. the market's sd and truncation bound
        typer.echo(f"  {key}: {value if isinstance(value, (int, str)) else _fmt_details(value)}")


def _fmt_details(value) -> str:
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_fmt(v, '.6g') for v in value) + "]"
    return _fmt(value, ".6g")


class PolicyClassName(str, Enum):
    tabular = "tabular"
    factored = "factored"
    fsc = "fsc"
    boltzmann = "boltzmann"


class Explore(str, Enum):
    greedy = "greedy"
    random = "random"


class TrustGeometry(str, Enum):
    whole = "whole"
    row = "row"


class Learner(str, Enum):
    is_ = "is"
    reinforce = "reinforce"
    sarsa = "sarsa"


PolicyClassOpt = Annotated[PolicyClassName, typer.Option("--policy-class", help="Policy class to search (factored: one table for the move and one for the write of --external-memory).")]
MemoryOpt = Annotated[Optional[int], typer.Option("--memory-states", min=1, max=256, help="Memory states of an fsc policy (default 2; at most 256).")]
FeaturesOpt = Annotated[Optional[str], typer.Option("--features", help="Boltzmann feature map (default: the world's).")]
MaximizeOpt = Annotated[Optional[str], typer.Option("--maximize", help="Reward source to maximise (needed when there are several).")]
ThetaOpt = Annotated[Optional[float], typer.Option("--theta", min=0.0, help="Controlled search: only policies with Σw̃² ≤ θ (thesis §3.3).")]
EstimatorOpt = Annotated[EstimatorName, typer.Option("--estimator", help="normalized (eq. 2.2) or unnormalized (eq. 2.1).")]


class Method(str, Enum):
    single = "single"
    joint = "joint"
    sum = "sum"
    mixture = "mixture"


ConstraintOpt = Annotated[
    Optional[list[str]],
    typer.Option("--constraint", help="Bound on a source's estimate, 'SOURCE>=VALUE' or 'SOURCE<=VALUE' (repeatable, in priority order; thesis §4.3)."),
]
ConstraintPessimismOpt = Annotated[
    Optional[float],
    typer.Option("--constraint-pessimism", min=0.0, metavar="C", help="With --constraint: a bound counts as met only by the estimate less C sigma sqrt(sum w~^2) (plus, for <=), sigma the spread of that source's stored returns: C standard errors of margin against the optimistic pick of a search that maximises another source. Off (0) by default."),
]
MethodOpt = Annotated[
    Optional[Method],
    typer.Option("--method", help="single source, joint maximisation (fig 4.1), weighted sum, or mixture of individual optima (fig 4.3)."),
]
JointOpt = Annotated[bool, typer.Option("--joint", help="Joint maximisation (thesis §4.2); same as --method joint.")]
WeightsOpt = Annotated[Optional[str], typer.Option("--weights", help="Source weights w1,w2,... (α = β for --joint).")]
AlphaOpt = Annotated[Optional[str], typer.Option("--alpha", help="Joint maximisation: starting-mixture weights α (comma-separated).")]
BetaOpt = Annotated[Optional[str], typer.Option("--beta", help="Joint maximisation: climbing weights β (comma-separated; default α).")]
FloorOpt = Annotated[Optional[float], typer.Option("--floor", min=0.0, max=0.5, help="Smallest probability search may use (default 1e-3).")]
SearchTolOpt = Annotated[Optional[float], typer.Option("--search-tol", help="One-source greedy search: stop climbing when a step gains less than this fraction of the estimate (default 1e-6).")]


def _floats(text: str | None, name: str) -> list[float] | None:
    if text is None:
        return None
    try:
        return [float(v) for v in text.split(",")]
    except ValueError:
        raise typer.BadParameter(f"must be comma-separated numbers, got {text!r}", param_hint=name) from None


def _method_args(method, joint, weights, alpha, beta):
    if joint:
        if method not in (None, Method.joint):
            raise typer.BadParameter("--joint conflicts with --method", param_hint="--joint")
        method = Method.joint
    w = _floats(weights, "--weights")
    a = _floats(alpha, "--alpha")
    if w is not None and a is not None:
        raise typer.BadParameter("give --weights or --alpha, not both", param_hint="--alpha")
    return (None if method is None else method.value), (a if a is not None else w), _floats(beta, "--beta")


def _print_search(d: dict, source: str | None) -> None:
    if "method" in d:
        typer.echo(f"{d['method']} maximisation ({d['phase']}): {d['message'] or 'done'}")
    else:
        typer.echo(f"estimated optimum after {d['n_iterations']} iterations ({'converged' if d['converged'] else 'NOT converged: ' + d['message']}), start: {d['start']}")
    for name, s in d["sources"].items():
        mark = " *" if source in (None, name) else ""
        typer.echo(f"  {name}: {_fmt(s['value'])} ± {_fmt(s['stderr'])}   ESS {_fmt(s['ess'])}   Σw̃² {_fmt(s['sum_sq_weights'])}{mark}")
    for c in d.get("constraints", []):
        typer.echo(_constraint_line(c))


def _constraint_line(c: dict) -> str:
    """One constraint row (:func:`isreplay.multi.constraint_row`) as ``optimize`` and ``learn`` print it."""
    se = "" if c["stderr"] is None else f" ± {_fmt(c['stderr'])}"
    k = "" if c["margin_stderrs"] is None else f", {c['margin_stderrs']:.2g} standard errors"
    met = "no estimate" if c["met"] is None else ("met" if c["met"] else "NOT met")
    return f"  constraint {c['constraint']}: estimate {_fmt(c['estimate'])}{se}, margin {_fmt(c['margin'])}{k} ({met})"


def _print_safety(d: dict, maximize: str | None, as_json: bool) -> None:
    """The safety test's outcome: the accepted policy, or "no solution found" with each bound."""
    t = d["safety_test"]
    if as_json:
        _print_json(d)
        return
    if d["solution"] is None:
        typer.echo(f"no solution found: the candidate chosen on {t['n_candidate_trials']} trials fails the safety test "
                   f"on {t['n_safety_trials']} held-out trials ({t['method']} bounds at confidence {t['confidence']:g})")
    else:
        _print_search(d, maximize)
        typer.echo(f"safety test passed on {t['n_safety_trials']} held-out trials ({t['method']} bounds at "
                   f"confidence {t['confidence']:g}; chosen on {t['n_candidate_trials']})")
    for c in t["bounds"]:
        typer.echo(f"  constraint {c['constraint']}: {c['side']} bound {_fmt(c['bound'])} (estimate "
                   f"{_fmt(c['estimate'])}) {'meets it' if c['met'] else 'does NOT meet it'}"
                   + ("" if c.get("reliable", True) else " (the bound is unreliable)"))
    for note in d.get("notes", []):
        typer.echo(f"note: {note}", err=True)
    if d["solution"] is not None:
        typer.echo(f"wrote {d['out']}")


@app.command()
def optimize(
    store: Annotated[Path, typer.Argument(help="Store directory.")],
    policy_class: PolicyClassOpt,
    out: Annotated[Path, typer.Option("--out", help="Where to write the best policy (JSON).")],
    memory_states: MemoryOpt = None,
    features: FeaturesOpt = None,
    maximize: MaximizeOpt = None,
    theta: ThetaOpt = None,
    estimator: EstimatorOpt = EstimatorName.normalized,
    constraint: ConstraintOpt = None,
    method: MethodOpt = None,
    joint: JointOpt = False,
    weights: WeightsOpt = None,
    alpha: AlphaOpt = None,
    beta: BetaOpt = None,
    floor: FloorOpt = None,
    search_tol: SearchTolOpt = None,
    constraint_pessimism: ConstraintPessimismOpt = None,
    confidence: Annotated[Optional[float], typer.Option(
        "--confidence", callback=_check_level, metavar="LEVEL",
        help="The safety test: split the trials (40% choose, 60% held out), choose on one part, and accept the "
             "policy only if, on the held-out part, the lower bound (upper, for <=) of every --constraint's source "
             "at this confidence meets it; else print 'no solution found' with each bound (exit 0, \"solution\": "
             "null in --json, nothing written to --out).")] = None,
    safety_method: Annotated[Optional[CIMethod], typer.Option(
        "--ci-method", help="The bound of the safety test: hcope (default; needs the return range) or any "
                            "--ci-method of 'estimate'.")] = None,
    return_range: ReturnRangeOpt = None,
    engine: EngineOpt = EngineName.local,
    scheduler: SchedulerOpt = None,
    memory_limit: MemoryLimitOpt = None,
    as_json: JsonFlag = False,
) -> None:
    """Find the policy of a class that maximises the estimate (greedy search, thesis §2.6; ch. 4 with several sources)."""
    from isreplay.api import optimize_store

    m, w, b = _method_args(method, joint, weights, alpha, beta)
    plan = _plan(store, engine, scheduler, memory_limit)
    result = optimize_store(store, policy_class.value, memory_states=memory_states, features=features, maximize=maximize,
                            theta=theta, normalized=estimator is EstimatorName.normalized, out=out, floor=floor,
                            constraints=constraint or (), method=m, weights=w, beta=b, search_tol=search_tol,
                            confidence=confidence, ci_method="hcope" if safety_method is None else safety_method.value,
                            return_range=_return_range(return_range), plan=plan,
                            constraint_pessimism=constraint_pessimism)
    d = _with_plan(result.to_dict(), plan)
    d["out"] = str(out) if confidence is None or d["solution"] is not None else None
    if confidence is not None:
        _print_safety(d, maximize, as_json)
        return
    if d.get("feasible") is False:
        typer.echo("warning: infeasible: no policy found meets every constraint; the margins shown are the best found", err=True)
    if as_json:
        _print_json(d)
        return
    _print_search(d, maximize)
    typer.echo(plan.describe())
    typer.echo(f"wrote {out}")


@app.command()
def learn(
    env: Annotated[str, typer.Argument(help="A registered Gymnasium id or module:callable.")],
    store: Annotated[Path, typer.Option("--store", help="Store directory (created if needed; an existing one is continued).")],
    policy_class: PolicyClassOpt,
    trials: Annotated[int, typer.Option("--trials", min=1, help="Total trials the store should hold when learning ends.")],
    memory_states: MemoryOpt = None,
    features: FeaturesOpt = None,
    maximize: MaximizeOpt = None,
    theta: ThetaOpt = None,
    estimator: Annotated[EstimatorName, typer.Option("--estimator", help="normalized (eq. 2.2) or unnormalized (eq. 2.1). One-source greedy learning with normalized searches and chooses on the per-decision normalised form (each step's reward weighted by its own prefix; eq. 2.2 where some trial has only logged propensities, or while every trial earns only at its last step); joint, mixture and bounded learning use eq. 2.2.")] = EstimatorName.normalized,
    seed: Annotated[Optional[int], _seed_option("Seed; trial k uses the seed S·1000003 + k, so reruns continue reproducibly")] = None,
    out: Annotated[Optional[Path], typer.Option("--out", help="Write the final policy here (JSON): chosen on the whole store after the last trial (one source: the largest estimate minus 0.5 sigma sqrt(sum w~^2) among the greedy optimum and the stored policies).")] = None,
    explore: Annotated[Explore, typer.Option("--explore", help="greedy: maximise the estimate; random: sample policies (thesis fig 2.4).")] = Explore.greedy,
    init: Annotated[Optional[Path], typer.Option("--init", help="First policy (default: uniform; random for fsc and factored).")] = None,
    learner: Annotated[Learner, typer.Option("--learner", help="is: importance sampling; reinforce: Williams' REINFORCE baseline; sarsa: tabular SARSA with the per-step change in info['net_worth'] as reward (the market worlds; thesis §5.2.3), from an empty store.")] = Learner.is_,
    until_stable: Annotated[bool, typer.Option("--until-stable", help="Stop early by the rule of thesis §5.2.3 (20 stable trials).")] = False,
    stall_window: Annotated[int, typer.Option("--stall-window", min=0, help="Greedy, one source: after N trials in a row that returned exactly the estimate (the best stored return), run a neighbour of the greedy policy not tried before (one decision, e.g. a table row or, for a factored table, one observation's joint action, moved to another vertex; single changes first); 0 disables.")] = 2,
    env_kwargs: EnvKwargs = None,
    external_memory: ExternalMemoryOpt = None,
    grid: GridOpt = GridMode.discrete,
    constraint: ConstraintOpt = None,
    method: MethodOpt = None,
    joint: JointOpt = False,
    weights: WeightsOpt = None,
    alpha: AlphaOpt = None,
    beta: BetaOpt = None,
    floor: Annotated[Optional[float], typer.Option("--floor", min=0.0, max=0.5, help="Smallest probability search may use (default 1e-3; 0.02 for --joint and --method mixture, whose joint climb needs trials that stray from the per-source optima to see a compromise).")] = None,
    search_tol: SearchTolOpt = None,
    phase_trials: Annotated[Optional[int], typer.Option("--phase-trials", min=1, help="--joint or --method mixture: trials of each source's own phase (thesis §4.2 step 1: single-source learning of source 1, then of source 2, ... until the store holds N, 2N, ... trials; the joint climb from their α-mixture runs the rest). Default: 30 % of --trials each of two sources (60 % split among the sources), at least 10.")] = None,
    explore_floor: Annotated[Optional[float], typer.Option("--explore-floor", min=0.0, max=0.5, help="One-source greedy learning: run the greedy policy mixed with the uniform one so that each of its probabilities is at least this (tables and controllers; ε-exploration); the search and --out keep --floor. Off by default.")] = None,
    pessimism: Annotated[Optional[float], typer.Option("--pessimism", min=0.0, help="One-source greedy learning: search the estimate less C sigma sqrt(sum w~^2) (C times its standard error were the returns' spread the same everywhere; 1/ESS of the whole-history weights) instead of the estimate, so the policy run is one the data supports. Off (0) by default.")] = None,
    constraint_pessimism: ConstraintPessimismOpt = None,
    trust_radius: Annotated[Optional[float], typer.Option("--trust-radius", min=0.0, help="One-source greedy learning: instead of the search over the whole class, small normalised gradient steps (0.1) from the last policy run, within this radius of it in natural coordinates (each distribution's logits; Boltzmann weights as they are), shrinking as R·sqrt(D/(D + k/B)) after k stored trials (D: --trust-decay, B: --batch); --out is that step on the final store. Off by default.")] = None,
    trust_decay: Annotated[Optional[float], typer.Option("--trust-decay", min=0.0, help="--trust-radius: D of the shrink (default 50; 0: a constant radius).")] = None,
    trust_geometry: Annotated[Optional[TrustGeometry], typer.Option("--trust-geometry", help="--trust-radius: 'whole' (default), one normalised step and one radius for the whole policy; 'row', one for each distribution (a table's row, a controller's distribution) and one for the other parameters, so rows whose gradient is small still move.")] = None,
    batch: Annotated[int, typer.Option("--batch", min=1, help="One-source greedy learning: trials run of each chosen policy (the search runs before every B-th trial of the store; the stopping rule counts searches). In isreplay's finite worlds, the robot and the market worlds a policy's B trials are simulated at once, the same trials as one by one.")] = 1,
    step_size: Annotated[float, typer.Option("--step-size", min=0.0, help="REINFORCE and SARSA: initial step size α₀.")] = 0.01,
    step_decay: Annotated[float, typer.Option("--step-decay", min=0.0, help="REINFORCE and SARSA: α_t = α₀ / (1 + decay·t).")] = 0.0,
    baseline: Annotated[Optional[float], typer.Option("--baseline", min=0.0, max=1.0, help="REINFORCE: decay of the moving-average return baseline (omit with --no-baseline).")] = 0.9,
    no_baseline: Annotated[bool, typer.Option("--no-baseline", help="REINFORCE without a baseline.")] = False,
    as_json: JsonFlag = False,
) -> None:
    """The live loop: optimise on the store, run one trial, append it, repeat.

    Several sources (--joint, --method mixture) learn in phases: each source alone
    first (--phase-trials each), then the joint climb from the α-mixture of their
    optima (thesis §4.2). With --constraint, while no stored policy meets the
    constraints the first unmet one is pushed (phase "push SOURCE"), then the bounded
    maximisation runs (phase "bounded", thesis §4.3.1); where the estimate of the
    source pushed or maximised gives no direction (every stored return the same, or
    the maximisation ending on the lowest), a random policy of the class runs
    instead, marked "random" ("random_trials" in --json). The written policy's
    estimate of each constraint is printed with its standard error and margin
    ("best_constraints"), with a note where the margin is under 2 standard errors.
    Each trial's phase is shown
    in [brackets] and listed in --json ("phases", "phase_spans"). Phase boundaries
    are trial counts of the store: rerun the same command to continue in its phase."""
    from isreplay.api import learn_in_env
    from isreplay.learn import SEED_STRIDE

    if learner is Learner.sarsa:  # the TD baseline of thesis §5.2.3 (isreplay.baselines.learn_sarsa)
        given = {"--policy-class other than tabular": policy_class.value != "tabular", "--constraint": constraint,
                 "--method/--joint/--weights": method or joint or weights, "--theta": theta is not None,
                 "--init": init, "--until-stable": until_stable, "--search-tol": search_tol is not None,
                 "--external-memory": external_memory, "--memory-states": memory_states, "--features": features,
                 "--explore random": explore is not Explore.greedy, "--explore-floor": explore_floor,
                 "--pessimism": pessimism, "--constraint-pessimism": constraint_pessimism,
                 "--trust-radius": trust_radius, "--trust-decay": trust_decay is not None,
                 "--trust-geometry": trust_geometry is not None, "--batch": batch != 1}
        _learn_sarsa(env, store, trials, seed, out, step_size, step_decay, _parse_env_kwargs(env_kwargs), as_json,
                     [k for k, v in given.items() if v])
        return
    m, w, b = _method_args(method, joint, weights, alpha, beta)
    _check_seed(seed, trials, SEED_STRIDE, "learn")

    def progress(it) -> None:
        if not as_json:
            est = "" if it.estimate is None else f"  estimate {_fmt(it.estimate)}"
            note = "  (neighbour of the greedy policy)" if it.explored else (
                "  (random: the estimate gives no direction)" if it.random and explore is Explore.greedy else "")
            phase = "" if it.phase is None else f"  [{it.phase}]"
            typer.echo(f"trial {it.trial_number:5d}/{trials}{phase}  return {', '.join(_fmt(v) for v in it.returns)}{est}{note}", err=True)

    with _counting_interrupts(store, "; run the same command to continue"):
        result, sources = learn_in_env(
            env, store, policy_class.value, trials, memory_states=memory_states, features=features, maximize=maximize,
            theta=theta, normalized=estimator is EstimatorName.normalized, seed=seed, explore=explore.value,
            init=init, learner=learner.value, until_stable=20 if until_stable else None,
            env_kwargs=_parse_env_kwargs(env_kwargs), external_memory=external_memory, out=out, progress=progress,
            grid=grid.value,
            floor=floor, constraints=constraint or (), method=m, weights=w, beta=b,
            reinforce_options={"step_size": step_size, "step_decay": step_decay, "baseline": None if no_baseline else baseline},
            stall_window=stall_window, search_tol=search_tol, phase_trials=phase_trials,
            explore_floor=explore_floor, pessimism=pessimism, constraint_pessimism=constraint_pessimism,
            trust_radius=trust_radius, trust_decay=trust_decay, batch=batch,
            trust_geometry=None if trust_geometry is None else trust_geometry.value,
        )
    d = result.to_dict(sources)
    if as_json:
        _print_json(d)
        return
    typer.echo(f"{store}: {d['n_trials']} trials ({d['n_new_trials']} new)" + ("; stopped: stable" if d["stopped_stable"] else ""))
    if d["best_estimate"] is not None:
        ess = "" if d["best_ess"] is None else f" (ESS {d['best_ess']:.3g} of {d['n_trials']} trials)"
        typer.echo(f"  estimate of the final policy: {_fmt(d['best_estimate'])}{ess}")
        for c in d["best_constraints"]:
            typer.echo(_constraint_line(c))
        for note in d["best_notes"]:
            typer.echo(f"note: {note}", err=True)
    if out is not None:
        typer.echo(f"wrote {out}")


def _learn_sarsa(env: str, store: Path, trials: int, seed, out, step_size: float, step_decay: float, env_kwargs,
                 as_json: bool, unused: list[str]) -> None:
    """``learn --learner sarsa``: :func:`isreplay.baselines.learn_sarsa_in_env`, printed as ``learn`` prints."""
    from isreplay.baselines import learn_sarsa_in_env
    from isreplay.errors import PolicyError

    if unused:
        raise PolicyError(f"--learner sarsa learns a table on the observation; it takes no {', '.join(unused)}")

    def progress(it) -> None:
        if not as_json:
            typer.echo(f"trial {it.trial_number:5d}/{trials}  return {', '.join(_fmt(v) for v in it.returns)}", err=True)

    with _counting_interrupts(store, "; SARSA does not continue a store (its Q table is not stored)"):
        result, sources = learn_sarsa_in_env(env, store, trials, seed=seed, env_kwargs=env_kwargs, out=out,
                                             progress=progress, alpha=step_size, alpha_decay=step_decay)
    d = result.to_dict(sources)
    if as_json:
        _print_json(d)
        return
    typer.echo(f"{store}: {d['n_trials']} trials ({d['n_new_trials']} new), SARSA")
    if out is not None:
        typer.echo(f"wrote {out}")


@app.command()
def evaluate(
    env: Annotated[str, typer.Argument(help="A registered Gymnasium id or module:callable.")],
    policy: Annotated[Path, typer.Option("--policy", help="Policy spec (JSON file).")],
    trials: Annotated[int, typer.Option("--trials", min=2, help="Number of separate trials (the thesis used 10,000).")] = 10_000,
    seed: Annotated[Optional[int], _seed_option("Seed for the world and the policy")] = None,
    env_kwargs: EnvKwargs = None,
    external_memory: ExternalMemoryOpt = None,
    grid: GridOpt = GridMode.discrete,
    as_json: JsonFlag = False,
) -> None:
    """Monte Carlo evaluation of a policy: mean return per source with its standard error."""
    from isreplay.api import evaluate_in_env

    kwargs = _parse_env_kwargs(env_kwargs)
    progress = None
    try:
        with _trial_progress(trials, quiet=as_json) as progress:
            result = evaluate_in_env(env, policy, trials, seed=seed, env_kwargs=kwargs,
                                     external_memory=external_memory, progress=progress, grid=grid.value)
    except KeyboardInterrupt:
        ran = 0 if progress is None else progress.done
        _interrupted(f"nothing was written (evaluate keeps no trials); {ran} of {trials} trials had run")
    if as_json:
        _print_json(result)
        return
    typer.echo(f"{trials} trials")
    for name, s in result["sources"].items():
        typer.echo(f"  {name}: {_fmt(s['value'])} ± {_fmt(s['stderr'])}")


@app.command()
def surface(
    store: Annotated[Path, typer.Argument(help="Store directory.")],
    target: Annotated[Path, typer.Option("--target", help="Policy whose parameters are varied (JSON file); the others stay fixed.")],
    vary: Annotated[
        list[str],
        typer.Option("--vary", help="A parameter and its grid, e.g. 'probs[0][0]=0:1:51' or 'weights[1]=-2:2:41'; give one or two."),
    ],
    out: Annotated[Path, typer.Option("--out", help="Where to write the plot (PNG).")],
    exact: Annotated[bool, typer.Option("--exact", help="Add the true surface (finite worlds).")] = False,
    estimator: EstimatorOpt = EstimatorName.normalized,
    source: Annotated[Optional[str], typer.Option("--source", help="Source to plot (default: the first).")] = None,
    ci: Annotated[Optional[float], typer.Option(
        "--ci", callback=_check_level, metavar="LEVEL",
        help="Add every grid point's confidence interval at this level (e.g. 0.95): the one 'estimate --ci' gives "
             "at that policy (same --ci-method, seed 0, resamples, return range), as ci_low/ci_high in --json and "
             "--csv and as a shaded band on a 1-D plot, hatched where the interval is unreliable (ci.reliable). "
             "Costly: a resampling method takes about as long per point as --ci-resamples estimates.")] = None,
    ci_method: CIMethodOpt = CIMethod.bootstrap,
    return_range: ReturnRangeOpt = None,
    ci_resamples: Annotated[Optional[int], typer.Option(
        "--ci-resamples", min=10, help="Bootstrap resamples per grid point (default 2000, as 'estimate --ci'; "
                                       "fewer is faster and coarser).")] = None,
    csv: Annotated[Optional[Path], typer.Option("--csv", help="Also write the grid as CSV, one line per point "
                                                "(values, stderr, intervals, exact, ESS, reliability).")] = None,
    engine: EngineOpt = EngineName.local,
    scheduler: SchedulerOpt = None,
    memory_limit: MemoryLimitOpt = None,
    as_json: JsonFlag = False,
) -> None:
    """The estimated return surface over one or two policy parameters, beside its variance proxy."""
    from isreplay.api import surface_from_store

    plan = _plan(store, engine, scheduler, memory_limit)
    with typer.progressbar(length=_grid_size(vary), label="intervals", file=sys.stderr,
                           hidden=ci is None or not sys.stderr.isatty()) as bar:
        result = surface_from_store(store, target, vary, normalized=estimator is EstimatorName.normalized, exact=exact,
                                    out=out, source=source, ci=ci, ci_method=ci_method.value,
                                    return_range=_return_range(return_range), ci_resamples=ci_resamples, csv=csv,
                                    progress=_Progress(bar), plan=plan)
    d = _with_plan(result.to_dict(), plan)
    d["out"] = str(out)
    if csv is not None:
        d["csv"] = str(csv)
    if as_json:
        _print_json(d)
        return
    typer.echo(f"surface over {' x '.join(a.label for a in result.axes)} ({' x '.join(map(str, result.shape))} points)"
               + (f"; {d['ci']['level']:g} intervals by {d['ci']['method']}" if "ci" in d else ""))
    name = source or result.sources[0]
    best = result.argmax(name)
    line = f"  {name}: largest estimate at {best}"
    if "ci" in d:
        pos = tuple(int(np.argmin(np.abs(a.values - v))) for a, v in zip(result.axes, best))
        src = {"ci_method": d["ci"]["method"], "ci_low": float(result.ci_low[name][pos]),
               "ci_high": float(result.ci_high[name][pos])}
        src = {k: (v if not isinstance(v, float) or math.isfinite(v) else None) for k, v in src.items()}
        line += f" ({_fmt(float(result.values[name][pos]))}{_ci_text(src, {'reliable': bool(result.ci_reliable[pos] == 1.0)})})"
    typer.echo(line + (f", largest exact value at {result.argmax(name, exact=True)}" if exact else ""))
    if "ci" in d:
        typer.echo(f"  intervals unreliable at {d['ci']['n_unreliable']} of {int(np.prod(result.shape))} grid points")
        for note in d["ci"]["notes"]:
            typer.echo(f"note: {note}", err=True)
    typer.echo(plan.describe())
    if csv is not None:
        typer.echo(f"wrote {csv}")
    typer.echo(f"wrote {out}")


def _grid_size(vary: list[str]) -> int:
    """The number of grid points the ``--vary`` specs ask for (1 where one cannot be read:
    the library says why)."""
    size = 1
    for v in vary:
        try:
            size *= max(int(v.rsplit(":", 1)[1]), 1)
        except (ValueError, IndexError):
            pass
    return size


class Judge(str, Enum):
    exact = "exact"
    evaluate = "evaluate"


@app.command()
def frontier(
    store: Annotated[Path, typer.Argument(help="Store directory (two or more reward sources).")],
    policy_class: PolicyClassOpt,
    out: Annotated[Path, typer.Option("--out", help="Where to write the frontier plot (PNG).")],
    sweep_constraint: Annotated[Optional[str], typer.Option("--sweep-constraint", help="Sweep a bound, e.g. 'collisions>=-1.5:-0.25:6' (lo:hi:n).")] = None,
    sweep_weights: Annotated[Optional[int], typer.Option("--sweep-weights", min=2, help="Sweep n source-1 weights from 0 to 1 (two sources).")] = None,
    method: Annotated[Method, typer.Option("--method", help="For a weight sweep: joint, sum or mixture.")] = Method.joint,
    maximize: MaximizeOpt = None,
    constraint: ConstraintOpt = None,
    memory_states: MemoryOpt = None,
    features: FeaturesOpt = None,
    judge: Annotated[Judge, typer.Option("--judge", help="exact (finite worlds) or evaluate (Monte Carlo).")] = Judge.exact,
    trials: Annotated[int, typer.Option("--trials", min=2, help="Monte Carlo trials per point with --judge evaluate.")] = 10_000,
    seed: Annotated[Optional[int], _seed_option("Seed of the Monte Carlo judge")] = 0,
    reference: Annotated[Optional[str], typer.Option("--reference", help="Hypervolume reference point r1,r2,... (default: 10% of each source's range below its worst judged value).")] = None,
    theta: ThetaOpt = None,
    floor: FloorOpt = None,
    ci: Annotated[Optional[float], typer.Option(
        "--ci", callback=_check_level, metavar="LEVEL",
        help="Give each point's estimate per-source confidence intervals at this level (e.g. 0.95): those of "
             "'estimate --ci' for its policy (same --ci-method, seed 0, return range); a joint mixture's "
             "componentwise estimate gets the interval of that combination. In --json as ci.sources, in the text "
             "beside each estimate, as error bars on the plot.")] = None,
    ci_method: CIMethodOpt = CIMethod.bootstrap,
    return_range: ReturnRangeOpt = None,
    as_json: JsonFlag = False,
) -> None:
    """The trade-off frontier: sweep a constraint or the weights, judge each policy, mark dominated points."""
    from isreplay.api import frontier_from_store

    front = frontier_from_store(
        store, policy_class.value, sweep_constraint=sweep_constraint, sweep_weights=sweep_weights, method=method.value,
        maximize=maximize, constraints=constraint or (), memory_states=memory_states, features=features, judge=judge.value,
        trials=trials, seed=seed, reference=_floats(reference, "--reference"), theta=theta, floor=floor, out=out,
        ci=ci, ci_method=ci_method.value, return_range=_return_range(return_range),
    )
    d = front.to_dict()
    d["out"] = str(out)
    if as_json:
        _print_json(d)
        return
    srcs = d["sources"]
    wide = 24 if ci is not None else 0
    typer.echo(f"{'setting':<28} " + " ".join(f"{'est ' + s:>14}" + (f" {'interval ' + s:>{wide}}" if wide else "")
                                              + f" {'judged ' + s:>16}" for s in srcs) + "  dominated")
    for p in d["points"]:
        typer.echo(f"{p['label']:<28} " + " ".join(
            f"{_fmt(p['estimate'][s], '>14.4g')}" + (f" {_point_ci_text(p, s):>{wide}}" if wide else "")
            + f" {_fmt(p['judged'][s], '>16.4g')}" for s in srcs) + ("  yes" if p["dominated"] else ""))
    typer.echo(f"hypervolume {_fmt(d['hypervolume'])} above reference point {d['reference_point']}")
    if ci is not None:
        first = d["points"][0]["ci"]
        bad = sum(not p["ci"]["reliable"] for p in d["points"])
        typer.echo(f"{first['level']:g} intervals by {first['method']}; unreliable (*) at {bad} of {len(d['points'])} points")
        shown: list[str] = []
        for p in d["points"]:
            for note in p["ci"]["notes"]:
                if note not in shown:
                    shown.append(note)
                    typer.echo(f"note: {p['label']}: {note}", err=True)
    typer.echo(f"wrote {out}")


def _point_ci_text(p: dict, source: str) -> str:
    """``[low, high]`` of a frontier point's interval on ``source`` (``[>= low]`` for a
    lower bound), ``*`` when it is unreliable."""
    iv = p["ci"]["sources"][source]
    mark = "" if p["ci"]["reliable"] else "*"
    if iv["ci_high"] is None and iv["ci_low"] is not None:
        return f"[>= {_fmt(iv['ci_low'], '.4g')}]{mark}"
    return f"[{_fmt(iv['ci_low'], '.4g')}, {_fmt(iv['ci_high'], '.4g')}]{mark}"


class ExportFormat(str, Enum):
    steps = "steps"
    minari = "minari"


@app.command("import")
def import_(
    log: Annotated[str, typer.Argument(help="A step log (.csv or .parquet, one row per step), or minari:DATASET "
                                            "(a Minari dataset id or local path).")],
    store: Annotated[Path, typer.Option("--store", help="Store directory (created if needed; else appended to).")],
    behaviour_policy: Annotated[Optional[list[str]], typer.Option(
        "--behaviour-policy", help="SPEC (a JSON policy file) for every episode, or ID=SPEC for the episodes of one "
                                   "behaviour id (repeatable). Episodes with a spec get mixture weights; the others "
                                   "need logged probabilities (per-trial weights).")] = None,
    world: Annotated[Optional[str], typer.Option("--world", help="World id for the store's world and spaces (else the "
                                                                  "log's metadata, an existing store, or the observed ranges).")] = None,
    env_kwargs: EnvKwargs = None,
    episode_col: Annotated[str, typer.Option("--episode-col", help="Episode id column.")] = "eps_id",
    step_col: Annotated[str, typer.Option("--step-col", help="Step index column.")] = "t",
    first_step: Annotated[int, typer.Option("--first-step", help="The step index of each episode's first step.")] = 0,
    obs_col: Annotated[Optional[list[str]], typer.Option("--obs-col", help="Observation column: one integer column, or "
                                                                           "several numeric ones for a vector (repeatable; default obs, or obs_0, obs_1, ...).")] = None,
    action_col: Annotated[str, typer.Option("--action-col", help="Action column.")] = "actions",
    reward_col: Annotated[Optional[list[str]], typer.Option("--reward-col", help="Reward column, one per source (repeatable; "
                                                                                 "default rewards, or every rewards_<source>).")] = None,
    prob_col: Annotated[Optional[str], typer.Option("--prob-col", help="Behaviour probability of the logged action (default action_prob).")] = None,
    logp_col: Annotated[Optional[str], typer.Option("--logp-col", help="Its log-probability instead (default action_logp, used when present).")] = None,
    policy_col: Annotated[Optional[str], typer.Option("--policy-col", help="Behaviour-policy id column (default policy_id when present).")] = None,
    propensity_info: Annotated[Optional[str], typer.Option("--propensity-info", help="minari: the infos key holding each step's behaviour probability.")] = None,
    skip_bad_episodes: Annotated[bool, typer.Option("--skip-bad-episodes", help="Import the good episodes and list the bad ones "
                                                                              "(without it, any bad value imports nothing: exit 1).")] = False,
    as_json: JsonFlag = False,
) -> None:
    """Import logged steps from another system (a CSV/Parquet step log, RLlib's names by default, or a Minari dataset).

    Every value is checked before anything is written: a missing or repeated step, a probability outside (0, 1],
    a reward that is not a finite number, an action outside the action space, or an episode split across two
    behaviour ids is reported with its row (counted from 1 after the header) and column, and nothing is imported.
    """
    from isreplay.io import StepColumns, import_minari, import_steps

    kwargs = _parse_env_kwargs(env_kwargs)
    if log.startswith("minari:"):
        result = import_minari(log[len("minari:"):], store, behaviour=behaviour_policy or (), propensity_info=propensity_info,
                               world=world, env_kwargs=kwargs, skip_bad=skip_bad_episodes)
    else:
        cols = StepColumns(episode=episode_col, step=step_col, obs=tuple(obs_col) if obs_col else None, action=action_col,
                           rewards=tuple(reward_col) if reward_col else None, prob=prob_col, logp=logp_col,
                           policy=policy_col, first_step=first_step)
        result = import_steps(log, store, cols, behaviour=behaviour_policy or (), world=world, env_kwargs=kwargs,
                              skip_bad=skip_bad_episodes)
    if as_json:
        _print_json(result)
        return
    typer.echo(f"imported {result['n_trials']} trials ({result['n_steps']} steps) from {log} into {store}")
    for pid, n in result["trials_per_policy"].items():
        typer.echo(f"  policy {pid}: {n} trials")
    for sk in result["skipped"]:
        where = f"row {sk['row']}, " if sk["row"] is not None else ""
        typer.echo(f"skipped episode {sk['episode']}: {where}column '{sk['column']}': {sk['problem']}", err=True)


@app.command()
def export(
    store: Annotated[Path, typer.Argument(help="Store directory.")],
    format: Annotated[ExportFormat, typer.Option("--format", help="steps (a long-format step log, RLlib's names) or minari.")],
    out: Annotated[str, typer.Option("--out", help="steps: FILE.parquet or FILE.csv; minari: a dataset id or a local path.")],
    as_json: JsonFlag = False,
) -> None:
    """Write a store as a step log or a Minari dataset (with its specs, so that 'import' gives it back)."""
    from isreplay.io import export_minari, export_steps

    result = export_steps(store, out) if format is ExportFormat.steps else export_minari(store, out)
    if as_json:
        _print_json(result)
        return
    typer.echo(f"exported {result['n_trials']} trials ({result['n_steps']} steps) of {store} to {out}")


# --------------------------------------------------------------------------- entry point
def main(argv: list[str] | None = None) -> None:
    """Console-script entry point: one-line errors, exit 1 for bad data, 2 for bad usage."""
    command = typer.main.get_command(app)
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv:
        argv = ["--help"]
    try:
        rv = command.main(args=argv, prog_name="isreplay", standalone_mode=False)
    except typer.Abort:
        typer.echo("isreplay: aborted", err=True)
        sys.exit(130)
    except KeyboardInterrupt:
        typer.echo("isreplay: interrupted", err=True)
        sys.exit(130)
    except IsReplayError as e:
        typer.echo(f"isreplay: error: {_one_line(str(e))}", err=True)
        sys.exit(1)
    except OSError as e:  # a read-only or full disk, a path that is a directory, ...
        typer.echo(f"isreplay: error: {os_error_message(e)}", err=True)
        sys.exit(1)
    except MemoryError:
        typer.echo("isreplay: error: out of memory", err=True)
        sys.exit(1)
    except typer.TyperException as e:  # usage errors (exit 2) and other command-line errors
        ctx = getattr(e, "ctx", None)
        hint = f" (see 'isreplay {ctx.info_name} --help')" if ctx is not None and ctx.parent is not None else ""
        typer.echo(f"isreplay: error: {_one_line(e.format_message())}{hint}", err=True)
        sys.exit(e.exit_code)
    sys.exit(rv if isinstance(rv, int) else 0)


def _one_line(msg: str) -> str:
    return " ".join(msg.split())


def os_error_message(e: OSError) -> str:
    """``path: reason`` for an OSError, on one line."""
    if e.strerror:
        where = " -> ".join(str(f) for f in (e.filename, e.filename2) if f is not None)
        return _one_line(f"{where}: {e.strerror}" if where else e.strerror)
    return _one_line(str(e)) or type(e).__name__


if __name__ == "__main__":  # pragma: no cover
    main()
