"""Shared helpers for the learning-experiment benchmarks (thesis figs 2.4, 3.4, 3.5, 3.7).

One learning run goes into a temporary store (:func:`run_one`); every policy the run
used is judged by its *exact* expected return on the world's finite model (for
external-memory runs, the wrapped world's model), so the curves carry no Monte Carlo
noise. Runs are spread over at most two processes (:func:`run_many`) and aggregated
into per-trial max / quartiles / median / min curves, as in thesis fig 3.4
(:func:`quantile_curves`, :func:`plot_curves`).

The scripts import this module as ``_harness`` (their own folder is on ``sys.path``
when run as ``python benchmarks/<script>.py``); the tests put ``benchmarks/`` on the
path themselves.
"""

from __future__ import annotations

import os

# one BLAS thread per process: the benchmarks use at most two cores, one per process
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import math
import tempfile
import time
import warnings
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

#: At most this many worker processes (the benchmarks' CPU budget).
MAX_WORKERS = 2

DEFAULT_OUT = Path(__file__).resolve().parent / "out"


# --------------------------------------------------------------------------- one run
@dataclass(frozen=True)
class RunSpec:
    """One learning run, as ``isreplay learn`` would do it.

    ``init``: ``"uniform"`` (the template), ``"random"`` (the class's random sampler
    seeded with ``seed``, as the CLI does for fsc and factored policies and random exploration) or
    ``"cli"`` (whatever the CLI would choose), or ``"dirichlet:C"`` (fsc only: every
    distribution drawn from a symmetric Dirichlet(C), C = 1 being the CLI's sampler). ``checkpoints``: for each n, the exact
    return of the greedy optimum of the estimate on the first n trials is recorded
    (with each estimator in ``checkpoint_estimators``); for greedy runs that is the
    policy chosen for trial n + 1, for random runs a separate search.
    """

    env_id: str
    policy_class: str
    n_trials: int
    seed: int
    learner: str = "is"  # "is" | "reinforce"
    memory_states: int | None = None
    external_memory: int | None = None
    features: str | None = None
    normalized: bool = True
    explore: str = "greedy"
    init: str = "cli"
    theta: float | None = None
    search_tol: float | None = None  # the greedy search's relative tolerance (None: search.SEARCH_FTOL)
    reinforce: tuple[tuple[str, Any], ...] = ()  # step_size, step_decay, baseline, floor
    checkpoints: tuple[int, ...] = ()
    checkpoint_estimators: tuple[bool, ...] = ()  # normalized flags; default (normalized,)
    label: str = ""


@dataclass
class RunResult:
    spec: RunSpec
    exact: np.ndarray  # [n_trials] exact expected return of the policy used at each trial
    returns: np.ndarray  # [n_trials] the sampled return of each trial
    estimates: np.ndarray  # [n_trials] the estimate of the chosen policy (nan if none)
    sum_sq: np.ndarray  # [n_trials] Σ w̃² of the chosen policy (nan if none; 1 = one trial carries all weight)
    params: list[list[float]]  # the parameters of the policy used at each trial
    checkpoint_exact: dict[str, dict[int, float]]  # "normalized"/"unnormalized" -> n -> exact return
    final_policy: dict
    seconds: float


def _make(spec: RunSpec):
    from isreplay.worlds import finite_model, make_env

    env = make_env(spec.env_id, None, external_memory=spec.external_memory)
    return env, finite_model(env)


def _init_policy(spec: RunSpec, template, sampler):
    if spec.init == "uniform":
        return None
    if spec.init.startswith("dirichlet:"):  # an fsc start drawn from Dirichlet(C), e.g. "dirichlet:10"
        from isreplay.policies import FSCPolicy

        if not isinstance(template, FSCPolicy):
            raise ValueError("init 'dirichlet:C' applies to fsc policies")
        c = float(spec.init.split(":", 1)[1])
        return FSCPolicy.random(template.n_observations, template.n_actions, template.n_memory,
                                np.random.default_rng(spec.seed), concentration=c)
    from isreplay.api import MEMORY_CLASSES

    if spec.init == "random" or (spec.init == "cli" and (spec.explore == "random" or spec.policy_class in MEMORY_CLASSES)):
        return sampler(np.random.default_rng(spec.seed))
    return None


def run_one(spec: RunSpec) -> RunResult:
    """Run one learning run in a temporary store; judge each used policy exactly."""
    from isreplay.api import policy_template, store_info_for_env
    from isreplay.exact import exact_returns
    from isreplay.learn import learn, reinforce
    from isreplay.search import SEARCH_FTOL, ConvergenceWarning, optimize_policy
    from isreplay.store import Store

    t0 = time.perf_counter()
    env, model = _make(spec)
    cache: dict[str, float] = {}

    def exact(policy, pid: str | None = None) -> float:
        if pid is not None and pid in cache:
            return cache[pid]
        v = float(exact_returns(model, policy)[0])
        if pid is not None:
            cache[pid] = v
        return v

    estimators = spec.checkpoint_estimators or (spec.normalized,)
    if spec.explore == "greedy":
        estimators = (spec.normalized,)  # the greedy runs' own estimator
    ckpt: dict[str, dict[int, float]] = {("normalized" if e else "unnormalized"): {} for e in estimators}
    iterations = []
    tol = SEARCH_FTOL if spec.search_tol is None else spec.search_tol
    with tempfile.TemporaryDirectory(prefix="isreplay-bench-") as tmp:
        store = Store.create(Path(tmp) / "store", store_info_for_env(env, spec.env_id, None, spec.external_memory))
        template, sampler = policy_template(spec.policy_class, store.info, spec.memory_states, spec.features)
        init = _init_policy(spec, template, sampler)
        if spec.learner == "reinforce":
            kw = dict(spec.reinforce)
            res = reinforce(env, store, init or template, spec.n_trials, seed=spec.seed, **kw)
            iterations = res.iterations
        elif spec.learner == "is":
            # random exploration: stop at each checkpoint to search the estimate there
            stops = sorted({n for n in spec.checkpoints if 0 < n < spec.n_trials} | {spec.n_trials})
            if spec.explore == "greedy":
                stops = [spec.n_trials]
            for n in stops:
                res = learn(env, store, template, n, normalized=spec.normalized, theta_max=spec.theta, seed=spec.seed,
                            explore=spec.explore, init=init, random_policy=sampler, search_tol=tol)
                iterations.extend(res.iterations)
                if n in spec.checkpoints and (spec.explore == "random" or n == spec.n_trials):
                    data = store.load()
                    for e in estimators:
                        with warnings.catch_warnings():
                            warnings.simplefilter("ignore", ConvergenceWarning)
                            opt = optimize_policy(data, template, normalized=e, theta_max=spec.theta, ftol=tol)
                        ckpt["normalized" if e else "unnormalized"][n] = exact(opt.policy)
        else:
            raise ValueError(f"unknown learner {spec.learner!r}")
    ex = np.array([exact(it.policy, it.policy_id) for it in iterations])
    if spec.learner == "is" and spec.explore == "greedy":
        key = "normalized" if spec.normalized else "unnormalized"
        for n in spec.checkpoints:
            if 0 < n < len(ex):
                ckpt.setdefault(key, {})[n] = float(ex[n])  # the policy chosen for trial n + 1
    final = iterations[-1].policy if iterations else None
    return RunResult(
        spec=spec,
        exact=ex,
        returns=np.array([float(it.returns[0]) for it in iterations]),
        estimates=np.array([np.nan if it.estimate is None else float(it.estimate) for it in iterations]),
        sum_sq=np.array([np.nan if it.sum_sq_weights is None else float(it.sum_sq_weights) for it in iterations]),
        params=[np.asarray(it.policy.params).round(4).tolist() for it in iterations],
        checkpoint_exact=ckpt,
        final_policy=final.to_spec() if final is not None else {},
        seconds=time.perf_counter() - t0,
    )


def cli_reading(env_id: str, policy_class: str, seed: int, budgets: Sequence[int], **learn_kwargs) -> dict[int, float]:
    """What a user gets: for each budget n, ``isreplay learn ENV --policy-class C --trials n
    --seed S --out p.json`` from an empty store (``api.learn_in_env``, the CLI's own call),
    and the exact expected return (first source) of the policy it writes."""
    import shutil

    from isreplay.api import learn_in_env
    from isreplay.exact import exact_returns
    from isreplay.worlds import finite_model, make_env

    model = finite_model(make_env(env_id, learn_kwargs.get("env_kwargs"), learn_kwargs.get("external_memory")))
    out = {}
    for n in budgets:
        d = tempfile.mkdtemp(prefix="isreplay-cli-")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                result, _ = learn_in_env(env_id, Path(d) / "store", policy_class, n, seed=seed, **learn_kwargs)
            out[n] = float(exact_returns(model, result.best)[0])
        finally:
            shutil.rmtree(d, ignore_errors=True)
    return out


def _cli_reading_job(args):
    env_id, policy_class, seed, budgets, kwargs = args
    return seed, cli_reading(env_id, policy_class, seed, budgets, **kwargs)


def cli_readings(env_id: str, policy_class: str, seeds: Sequence[int], budgets: Sequence[int],
                 workers: int = MAX_WORKERS, **learn_kwargs) -> dict[int, dict[int, float]]:
    """:func:`cli_reading` for every seed, over at most :data:`MAX_WORKERS` processes."""
    jobs = [(env_id, policy_class, s, tuple(budgets), learn_kwargs) for s in seeds]
    workers = max(1, min(int(workers), MAX_WORKERS, len(jobs)))
    if workers == 1:
        return dict(map(_cli_reading_job, jobs))
    with ProcessPoolExecutor(workers) as pool:
        return dict(pool.map(_cli_reading_job, jobs))


def run_many(specs: Sequence[RunSpec], workers: int = MAX_WORKERS,
             progress: Callable[[RunResult], None] | None = None) -> list[RunResult]:
    """Run ``specs`` over at most :data:`MAX_WORKERS` processes; results in spec order.

    Specs are submitted longest first (by ``n_trials``) so the two processes finish
    together.
    """
    workers = max(1, min(int(workers), MAX_WORKERS, len(specs)))
    if workers == 1:
        out = []
        for s in specs:
            r = run_one(s)
            if progress:
                progress(r)
            out.append(r)
        return out
    order = sorted(range(len(specs)), key=lambda i: -specs[i].n_trials)
    results: list[RunResult | None] = [None] * len(specs)
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = {pool.submit(run_one, specs[i]): i for i in order}
        for fut in as_completed(futures):
            r = fut.result()
            results[futures[fut]] = r
            if progress:
                progress(r)
    return results  # type: ignore[return-value]


# --------------------------------------------------------------------------- aggregates
def curves_of(results: Iterable[RunResult]) -> np.ndarray:
    """``[runs, trials]`` exact returns of the policies used."""
    rows = [r.exact for r in results]
    n = min(len(r) for r in rows)
    return np.stack([r[:n] for r in rows])


QUANTILES = (("max", 1.0), ("q3", 0.75), ("median", 0.5), ("q1", 0.25), ("min", 0.0))


def quantile_curves(curve: np.ndarray) -> dict[str, np.ndarray]:
    """Per trial: max, third quartile, median, first quartile, min across runs (fig 3.4)."""
    return {name: np.quantile(curve, q, axis=0) for name, q in QUANTILES}


def first_reaching(row: np.ndarray, threshold: float) -> int | None:
    """The 1-based trial number at which ``row`` first reaches ``threshold`` (None if never)."""
    hit = np.flatnonzero(np.asarray(row) >= threshold)
    return int(hit[0]) + 1 if len(hit) else None


def count_reaching(curve: np.ndarray, threshold: float, within: int) -> dict[str, int]:
    """Runs whose policy reached ``threshold`` within ``within`` trials, two readings:
    ``best``: some policy used in trials 1..within; ``at``: the policy used at trial ``within``."""
    c = curve[:, :within]
    return {"best": int(np.sum(c.max(axis=1) >= threshold)), "at": int(np.sum(c[:, -1] >= threshold)),
            "runs": int(curve.shape[0])}


def median_trials_to(curve: np.ndarray, threshold: float) -> tuple[float, list[int | None]]:
    """Median over runs of the first trial reaching ``threshold`` (runs that never do count as ∞)."""
    firsts = [first_reaching(r, threshold) for r in curve]
    vals = np.array([math.inf if f is None else f for f in firsts], dtype=float)
    return float(np.median(vals)), firsts


def quantiles_of(values: Sequence[float]) -> dict[str, float]:
    """The five quantiles (max, q3, median, q1, min) of a list of values."""
    v = np.asarray(values, dtype=float)
    return {name: float(np.quantile(v, q)) for name, q in QUANTILES}


def summary_at(curve: np.ndarray, trials: Sequence[int]) -> dict[int, dict[str, float]]:
    """The five quantiles of the exact return at the given 1-based trial numbers."""
    out = {}
    for t in trials:
        if 1 <= t <= curve.shape[1]:
            col = curve[:, t - 1]
            out[t] = {name: float(np.quantile(col, q)) for name, q in QUANTILES}
    return out


# --------------------------------------------------------------------------- output
def fmt_q(d: dict[str, float], digits: int = 1) -> str:
    """``median [q1, q3] (min–max)``."""
    f = f"{{:.{digits}f}}"
    return (f"{f.format(d['median'])} [{f.format(d['q1'])}, {f.format(d['q3'])}] "
            f"({f.format(d['min'])}–{f.format(d['max'])})")


def print_table(headers: Sequence[str], rows: Sequence[Sequence[Any]], title: str | None = None) -> None:
    cells = [[str(c) for c in row] for row in rows]
    widths = [max(len(h), *(len(r[i]) for r in cells)) if cells else len(h) for i, h in enumerate(headers)]
    if title:
        print(title)
    print("  ".join(h.ljust(w) for h, w in zip(headers, widths)))
    print("  ".join("-" * w for w in widths))
    for r in cells:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)))
    print()


def plot_curves(curves: dict[str, np.ndarray], path: str | Path, title: str, ylabel: str,
                optimum: float | None = None) -> Path:
    """Save a max/quartiles/median/min plot per curve (thesis fig 3.4 style).

    Uses :func:`isreplay.plots.plot_learning_curves` when the library has it, else
    draws the same figure here (matplotlib, Agg backend).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    import matplotlib

    matplotlib.use("Agg")
    try:
        from isreplay.plots import plot_learning_curves  # type: ignore[import-not-found]
    except ImportError:
        plot_learning_curves = None
    if plot_learning_curves is not None:
        plot_learning_curves(curves, path, title, ylabel)
        return path
    import matplotlib.pyplot as plt

    n = len(curves)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 3.4), sharey=True, squeeze=False)
    styles = {"max": ("k", 0.8, ":"), "q3": ("k", 1.0, "--"), "median": ("k", 1.8, "-"),
              "q1": ("k", 1.0, "--"), "min": ("k", 0.8, ":")}
    for ax, (name, curve) in zip(axes[0], curves.items()):
        q = quantile_curves(np.asarray(curve, dtype=float))
        x = np.arange(1, curve.shape[1] + 1)
        ax.fill_between(x, q["q1"], q["q3"], color="0.85", lw=0)
        for k, (color, lw, ls) in styles.items():
            ax.plot(x, q[k], color=color, lw=lw, ls=ls, label=k if name == next(iter(curves)) else None)
        if optimum is not None:
            ax.axhline(optimum, color="tab:red", lw=0.8, alpha=0.7)
        ax.set_title(f"{name} ({curve.shape[0]} runs)", fontsize=9)
        ax.set_xlabel("trial")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel(ylabel)
    axes[0][0].legend(fontsize=7, loc="lower right")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def positive_int(text: str) -> int:
    """An argparse type: a whole number ≥ 1 (else a usage error naming the value)."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {n}")
    return n


def base_parser(description: str, runs: int, trials: int) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=positive_int, default=runs, help=f"independent runs (seeds 0..runs-1; default {runs})")
    p.add_argument("--trials", type=positive_int, default=trials, help=f"trials per run (default {trials})")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="folder for the PNG and JSON (default benchmarks/out/)")
    p.add_argument("--json", action="store_true", help="print the figures as JSON instead of tables")
    p.add_argument("--workers", type=positive_int, default=MAX_WORKERS, help=f"processes (at most {MAX_WORKERS})")
    return p


def to_jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return to_jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        v = float(x)
        if not math.isfinite(v):
            return None
        return round(v, 6) if v == 0 or abs(v) >= 1e-3 else float(f"{v:.6g}")  # small values keep 6 digits
    if isinstance(x, np.integer):
        return int(x)
    return x


def environment() -> dict:
    """The Python, the packages and the CPU a figure was measured with: greedy learning
    branches on rounding-level differences (ties, near-equal estimates), so another
    numpy/scipy build or CPU can take another search path from the same seed."""
    import platform
    from importlib import metadata

    versions = {}
    for name in ("numpy", "scipy", "polars", "pyarrow", "gymnasium"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    return {"python": platform.python_version(), **versions, "cpu": cpu}


def report_side_by_side(record: dict, path: str | Path, as_json: bool, title: str,
                        timings: Sequence[tuple[str, float]], same: bool, same_what: str) -> int:
    """The end of a side-by-side speed benchmark: ``record`` written to ``path``
    (:func:`write_json`), then printed as JSON or as ``title``, the two wall times and
    their ratio (second / first), and whether the runs agree (``same_what``). Returns the
    exit status: 1 unless they agree."""
    write_json(record, path)
    if as_json:
        print(json.dumps(to_jsonable(record), indent=1))
    else:
        print(title)
        for label, seconds in timings:
            print(f"  {label + ':':<34}{seconds:8.1f} s")
        print(f"  ratio {timings[1][1] / timings[0][1]:.2f}x; {same_what}: {'yes' if same else 'NO'}")
    return 0 if same else 1


def write_json(obj: dict, path: str | Path) -> Path:
    """``obj`` as JSON at ``path``, with the measuring :func:`environment` (unless ``obj``
    has one)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(obj, dict) and "environment" not in obj:
        obj = {**obj, "environment": environment()}
    path.write_text(json.dumps(to_jsonable(obj), indent=1) + "\n")
    return path


def run_record(r: RunResult) -> dict:
    """The JSON form of one run (curves and timings, not the parameter history)."""
    return {
        "label": r.spec.label, "seed": r.spec.seed, "seconds": r.seconds,
        "exact": r.exact, "returns": r.returns, "estimates": r.estimates, "sum_sq_weights": r.sum_sq,
        "checkpoint_exact": r.checkpoint_exact,
        "final_policy": r.final_policy,
    }
