"""Trade-off frontiers: sweep a constraint level or the source weights (thesis figs 4.3, 4.5).

Each point of a sweep is a policy chosen on the current estimates (bounded, joint,
weighted-sum or mixture maximisation, :mod:`isreplay.multi`) and then judged by the
truth: exact evaluation on a finite world, or Monte Carlo evaluation. The front marks
dominated points and reports the hypervolume of the judged points above a stated
reference point (the multi-objective RL literature's metric).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from isreplay.errors import PolicyError
from isreplay.estimators import ReplayData
from isreplay.multi import Bound, MultiResult, choose_policy, hypervolume, pareto_mask
from isreplay.policies import Policy


def parse_sweep(text: str) -> tuple[str, str, np.ndarray]:
    """``'SOURCE>=lo:hi:n'`` → (source, op, levels)."""
    try:
        head, grid = text.rsplit("=", 1)
        op = head[-1] + "="
        source = head[:-1]
        lo, hi, n = grid.split(":")
        levels = np.linspace(float(lo), float(hi), int(n))
        Bound.parse(f"{source}{op}0")
    except (ValueError, PolicyError):
        raise PolicyError(f"sweep {text!r} must look like 'SOURCE>=lo:hi:n' or 'SOURCE<=lo:hi:n'") from None
    if len(levels) < 1:
        raise PolicyError("a sweep needs at least one level")
    return source, op, levels


@dataclass
class FrontierPoint:
    label: str
    setting: dict
    estimate: dict[str, float]
    judged: dict[str, float]
    judged_stderr: dict[str, float] | None
    feasible: bool
    policy: dict
    dominated: bool = False


@dataclass
class Frontier:
    sources: tuple[str, ...]
    points: list[FrontierPoint] = field(default_factory=list)
    judge: str = "exact"
    reference: np.ndarray | None = None
    hypervolume: float = float("nan")

    def finish(self, reference: Sequence[float] | None = None) -> "Frontier":
        vals = np.array([[p.judged[s] for s in self.sources] for p in self.points])
        mask = pareto_mask(vals)
        for p, keep in zip(self.points, mask):
            p.dominated = not bool(keep)
        if reference is None:  # default: 10% of each source's range below its worst judged value
            lo, hi = vals.min(axis=0), vals.max(axis=0)
            reference = lo - 0.1 * np.where(hi > lo, hi - lo, 1.0)
        self.reference = np.asarray(reference, float)
        self.hypervolume = hypervolume(vals, self.reference)
        return self

    def to_dict(self) -> dict:
        return {
            "sources": list(self.sources),
            "judge": self.judge,
            "reference_point": None if self.reference is None else self.reference.tolist(),
            "hypervolume": self.hypervolume,
            "points": [vars(p).copy() for p in self.points],
        }


def sweep(
    data: ReplayData,
    template: Policy,
    settings: Sequence[dict],
    judge: Callable[[Policy], tuple[np.ndarray, np.ndarray | None]],
    *,
    judge_name: str = "exact",
    reference: Sequence[float] | None = None,
    progress: Callable[[int], None] | None = None,
    **choose_kw,
) -> Frontier:
    """Choose a policy for each setting (kwargs of :func:`choose_policy`) and judge it."""
    sources = data.batch.sources
    front = Frontier(tuple(sources), judge=judge_name)
    for i, setting in enumerate(settings):
        kw = {**choose_kw, **setting}
        r: MultiResult = choose_policy(data, template, **kw)
        value, err = judge(r.policy)
        label = ", ".join(str(b) for b in kw.get("bounds", ())) or f"weights {list(map(float, kw.get('weights') or []))}"
        front.points.append(FrontierPoint(
            label=label,
            setting={k: ([str(b) for b in v] if k == "bounds" else (list(map(float, v)) if isinstance(v, (list, tuple, np.ndarray)) else v))
                     for k, v in setting.items()},
            estimate={s: r.estimate.sources[s].value for s in sources},
            judged={s: float(value[k]) for k, s in enumerate(sources)},
            judged_stderr=None if err is None else {s: float(err[k]) for k, s in enumerate(sources)},
            feasible=r.feasible,
            policy=r.policy.to_spec(),
        ))
        if progress is not None:
            progress(i + 1)
    return front.finish(reference)
