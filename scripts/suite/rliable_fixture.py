#!/usr/bin/env python3
"""Writes the fixture that checks `octorm suite report`'s statistics (`src/suite/stats.rs`)
against rliable (Agarwal et al., "Deep RL at the Edge of the Statistical Precipice", 2021):
two score matrices and what rliable computes from them.

    python -m venv /tmp/rlenv && /tmp/rlenv/bin/pip install rliable==1.2.0 "pandas<3"
    /tmp/rlenv/bin/python scripts/suite/rliable_fixture.py --out tests/data/suite/rliable_fixture.json
    cargo test --test suite_report     # octorm against it; no Python needed

Checked with rliable 1.2.0, arch 7.2.0, numpy 2.4.6, scipy 1.17.1 and pandas 2.3.3 (the script
records the versions it ran with in the fixture). pandas is pinned because arch 7.2.0 does not
import with pandas 3 (`deprecate_kwarg() missing 1 required positional argument`), and
`import rliable` imports arch. About ten minutes on one core, nearly all of it the probability of
improvement's bootstraps (26 Mann-Whitney tests per replicate).

The matrices are made up, from a fixed seed, to look like human-normalised Atari 100k scores
(5 runs x 26 games: most games between 0 and 1, a few far above, some below 0): `scores_x`, and
`scores_y`, a weaker algorithm on the same games. Two games are there for the edge cases of the
probability of improvement: Freeway is 0 on every run of both (rliable's equal-columns branch,
1/2), and BattleZone's runs share values across the two (ties count 1/2).

Recorded from rliable, for `scores_x`:
- the point estimates of `aggregate_mean`, `aggregate_median`, `aggregate_iqm` and
  `aggregate_optimality_gap` (gamma = 1), in one `get_interval_estimates` call as rliable's
  README does, and the run-score distribution (`create_performance_profile`) at `taus`;
- their 95 % percentile intervals from rliable's `StratifiedBootstrap` at `--reps` replicates;
- `probability_of_improvement(scores_x, scores_y)` with its interval
  (`StratifiedIndependentBootstrap`, each matrix resampled on its own).

Bootstrap intervals are Monte-Carlo estimates: another seed gives other ends. So that a test can
tell a different bootstrap from a different draw, every interval is computed `--repeats` more
times with other seeds, and the fixture stores, per interval end, the mean and the standard
deviation across all the repetitions (`*_mean`, `*_sd`): the standard error of one bootstrap's
interval end at `--reps` replicates. rliable draws its resampling indices from numpy's global
generator (`np.random.choice`, whatever `random_state` says), so each repetition seeds it with
`np.random.seed`.
"""

import argparse
import json
import sys
import time

import arch
import numpy as np
import rliable
import scipy
from rliable import library as rly
from rliable import metrics

GAMES = [
    "alien", "amidar", "assault", "asterix", "bank_heist", "battle_zone", "boxing", "breakout",
    "chopper_command", "crazy_climber", "demon_attack", "freeway", "frostbite", "gopher", "hero",
    "jamesbond", "kangaroo", "krull", "kung_fu_master", "ms_pacman", "pong", "private_eye",
    "qbert", "road_runner", "seaquest", "up_n_down",
]
RUNS = 5
TAUS = [-0.25, 0.0, 0.1, 0.25, 0.5, 1.0, 2.0]
AGGREGATES = ["mean", "median", "iqm", "optimality_gap"]


def make_scores(seed):
    """Two (runs x games) matrices of made-up human-normalised scores, rounded to 6 decimals so
    that the JSON holds them exactly as written."""
    rng = np.random.default_rng(seed)
    games = len(GAMES)
    # Per game: a typical level (log-normal, so a few games sit far above human) and a spread
    # that grows with it, as seeds of one algorithm spread more on games it does well on.
    level = np.exp(rng.normal(-0.9, 1.3, games)) - 0.08
    spread = 0.08 + 0.35 * np.abs(level)
    x = level + spread * rng.standard_normal((RUNS, games))
    y = 0.75 * level + spread * rng.standard_normal((RUNS, games))
    freeway = GAMES.index("freeway")
    x[:, freeway] = 0.0
    y[:, freeway] = 0.0
    battle = GAMES.index("battle_zone")
    shared = np.round(rng.normal(0.1, 0.05, 3), 6)
    x[:3, battle] = shared
    y[2:, battle] = shared
    return np.round(x, 6), np.round(y, 6)


def aggregate_func(scores):
    return np.array([
        metrics.aggregate_mean(scores),
        metrics.aggregate_median(scores),
        metrics.aggregate_iqm(scores),
        metrics.aggregate_optimality_gap(scores, gamma=1),
    ])


def poi_func(scores_x, scores_y):
    return np.array([metrics.probability_of_improvement(scores_x, scores_y)])


def profile_func(scores):
    return rly.score_distributions(scores, np.array(TAUS))


def intervals(seed, reps, x, y):
    """Point estimates and (lower, upper) rows of every statistic with numpy's global generator
    seeded with `seed`."""
    np.random.seed(seed)
    point, ci = rly.get_interval_estimates({"x": x}, aggregate_func, reps=reps)
    np.random.seed(seed)
    ppoint, pci = rly.get_interval_estimates({"x": x}, profile_func, reps=reps)
    np.random.seed(seed)
    ipoint, ici = rly.get_interval_estimates({"xy": [x, y]}, poi_func, reps=reps)
    return (
        (point["x"], ci["x"]),
        (ppoint["x"], pci["x"]),
        (ipoint["xy"], ici["xy"]),
    )


def summary(point, first, repeats):
    """One statistic's record: rliable's point estimate and interval at the first seed, and the
    interval ends' mean and standard deviation over every seed."""
    ends = np.array(repeats)  # (seeds, 2)
    return {
        "point": float(point),
        "lower": float(first[0]),
        "upper": float(first[1]),
        "lower_mean": float(ends[:, 0].mean()),
        "upper_mean": float(ends[:, 1].mean()),
        "lower_sd": float(ends[:, 0].std(ddof=1)),
        "upper_sd": float(ends[:, 1].std(ddof=1)),
    }


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=37, help="the score matrices' generator")
    p.add_argument("--reps", type=int, default=2000, help="bootstrap replicates per interval")
    p.add_argument("--repeats", type=int, default=20, help="extra seeds for the Monte-Carlo error")
    args = p.parse_args()

    x, y = make_scores(args.seed)
    agg_ends = {k: [] for k in AGGREGATES}
    prof_ends = [[] for _ in TAUS]
    poi_ends = []
    first = None
    start = time.time()
    for i in range(args.repeats + 1):
        (ap, aci), (pp, pci), (ip, ici) = intervals(i, args.reps, x, y)
        if first is None:
            first = (ap, aci), (pp, pci), (ip, ici)
        for j, k in enumerate(AGGREGATES):
            agg_ends[k].append(aci[:, j])
        for j in range(len(TAUS)):
            prof_ends[j].append(pci[:, j])
        poi_ends.append(ici[:, 0])
        print(f"seed {i}: {time.time() - start:.0f} s", file=sys.stderr)
    (ap, aci), (pp, pci), (ip, ici) = first

    fixture = {
        "about": "made by scripts/suite/rliable_fixture.py; checked by tests/suite_report.rs",
        "versions": {
            "python": sys.version.split()[0],
            "rliable": getattr(rliable, "__version__", "1.2.0"),
            "arch": arch.__version__,
            "numpy": np.__version__,
            "scipy": scipy.__version__,
            "pandas": __import__("pandas").__version__,
        },
        "seed": args.seed,
        "reps": args.reps,
        "confidence": 0.95,
        "seeds": args.repeats + 1,
        "games": GAMES,
        "scores_x": x.tolist(),
        "scores_y": y.tolist(),
        "aggregates": {
            k: summary(ap[j], aci[:, j], agg_ends[k]) for j, k in enumerate(AGGREGATES)
        },
        "probability_of_improvement": summary(ip[0], ici[:, 0], poi_ends),
        "profile": {
            "taus": TAUS,
            "points": [summary(pp[j], pci[:, j], prof_ends[j]) for j in range(len(TAUS))],
        },
    }
    with open(args.out, "w") as f:
        json.dump(fixture, f, indent=1)
        f.write("\n")
    print(f"wrote {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
