"""Robot collision world: the check figures of ``shared/worlds.md`` under several readings.

The spec's check (Monte Carlo, "k steps right, then down") says k = 0 gives goal 8.6
and collisions −0.50, k = 3 gives goal 5.2 and collisions −0.04. This script simulates
"k right, then down" (20,000 trials, T = 20, S = (1, 0), E = (1, −6), wall x = 0, moves
intended 50 %, rotated ±45° 25 % each) under the readings of the text that differ:

* ``goal``: a step pays when it *starts* within the radius (isreplay's world) or when it
  *ends* there;
* ``segment``: the robot stops when its path during a step passes within the radius
  (not only its end point);
* ``wall``: a move that would cross the wall slides along it (x := 0) or is cancelled;
* the radius 1 (the spec), 1.5 and 2.

No reading gives both check figures, so the spec needs correcting before fig 4.5 can
be judged (issue 5). ``python benchmarks/robot_spec_readings.py [--trials N]``
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np

H = np.sqrt(0.5)
MOVES = np.array([[[-1, 0], [-H, -H], [-H, H]], [[1, 0], [H, H], [H, -H]], [[0, -1], [H, -H], [-H, -H]]])
SPEC = {0: (8.6, -0.50), 3: (5.2, -0.04)}


def _segment_distance(p, q, e):
    d = q - p
    t = np.clip(((e - p) * d).sum(1) / np.maximum((d * d).sum(1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p + t[:, None] * d - e, axis=1)


def simulate(k, *, pay_on="start", segment=False, wall="slide", radius=1.0, n=20_000, horizon=20, seed=0):
    rng = np.random.default_rng(seed)
    end = np.array([1.0, -6.0])
    pos = np.tile([1.0, 0.0], (n, 1))
    stopped = np.zeros(n, bool)
    goal, coll = np.zeros(n), np.zeros(n)
    for t in range(horizon):
        a = np.full(n, 1 if t < k else 2)
        u = rng.random(n)
        new = pos + MOVES[a, np.where(u < 0.5, 0, np.where(u < 0.75, 1, 2))]
        hit = (new[:, 0] < 0) & ~stopped
        if wall == "cancel":
            new[hit] = pos[hit]
        else:
            new[hit, 0] = 0.0
        coll -= hit
        new[stopped] = pos[stopped]
        dist = _segment_distance(pos, new, end) if segment else np.linalg.norm(new - end, axis=1)
        within = dist <= radius + 1e-9
        goal += stopped if pay_on == "start" else (stopped | within)
        stopped |= within
        pos = new
    return float(goal.mean()), float(coll.mean())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trials", type=int, default=20_000)
    args = p.parse_args(argv)
    print(f"{'goal paid on':>12} {'segment':>7} {'wall':>6} {'radius':>6} | {'k=0 goal':>8} {'coll':>6} | {'k=3 goal':>8} {'coll':>6}")
    print(f"{'spec':>12} {'':>7} {'':>6} {'':>6} | {SPEC[0][0]:8.2f} {SPEC[0][1]:6.2f} | {SPEC[3][0]:8.2f} {SPEC[3][1]:6.2f}")
    for pay_on, segment, wall, radius in itertools.product(("start", "end"), (False, True), ("slide", "cancel"), (1.0, 1.5, 2.0)):
        r0 = simulate(0, pay_on=pay_on, segment=segment, wall=wall, radius=radius, n=args.trials)
        r3 = simulate(3, pay_on=pay_on, segment=segment, wall=wall, radius=radius, n=args.trials)
        print(f"{pay_on:>12} {str(segment):>7} {wall:>6} {radius:6.1f} | {r0[0]:8.2f} {r0[1]:6.2f} | {r3[0]:8.2f} {r3[1]:6.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
