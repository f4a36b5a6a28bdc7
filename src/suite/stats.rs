//! The field's aggregate statistics of a benchmark's scores (Agarwal et al., "Deep RL at the
//! Edge of the Statistical Precipice", 2021, and their library rliable): mean, median,
//! interquartile mean and optimality gap of normalised scores, the run-score distribution
//! (performance profile), the probability of improvement of one algorithm over another, and
//! percentile intervals from a stratified bootstrap.
//!
//! Everything works on [`Scores`]: per game, the scores of its runs. rliable takes a
//! runs x games matrix; a suite with runs still missing has games with fewer runs, so the games
//! may differ in length here. Where every game has the same number of runs each function
//! computes what rliable's function of the same name computes (checked against rliable in
//! `tests/suite_report.rs`; docs/statistics.md has the definitions and the comparison).
//!
//! The bootstraps draw from ChaCha8 seeded with [`Bootstrap::seed`], so a report is the same
//! on every machine and every run.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Scores that cannot be aggregated.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StatsError {
    #[error("no scores: at least one game with one run is needed")]
    Empty,
    #[error("game {game} (counting from 0) has no runs")]
    NoRuns { game: usize },
    #[error("game {game}, run {run} (counting from 0): the score {value} is not finite")]
    NotFinite { game: usize, run: usize, value: f64 },
    #[error(
        "the two sets of scores cover {x} and {y} games: the probability of improvement \
         compares them game by game"
    )]
    GameCount { x: usize, y: usize },
    #[error("a bootstrap needs at least one sample")]
    NoSamples,
    #[error("the confidence level {0} is not between 0 and 1")]
    Confidence(f64),
}

/// Scores of runs, grouped by game (the bootstrap's strata): `games()[g]` holds game `g`'s
/// runs. Every game has at least one run and every score is finite.
#[derive(Debug, Clone, PartialEq)]
pub struct Scores {
    games: Vec<Vec<f64>>,
}

impl Scores {
    /// Scores per game; refuses no games, a game without runs and scores that are not finite.
    pub fn new(games: Vec<Vec<f64>>) -> Result<Self, StatsError> {
        if games.is_empty() {
            return Err(StatsError::Empty);
        }
        for (g, runs) in games.iter().enumerate() {
            if runs.is_empty() {
                return Err(StatsError::NoRuns { game: g });
            }
            if let Some((r, &value)) = runs.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                return Err(StatsError::NotFinite {
                    game: g,
                    run: r,
                    value,
                });
            }
        }
        Ok(Self { games })
    }

    /// rliable's layout, a matrix of `rows[run][game]` (every row as long as the first).
    pub fn from_runs_by_games(rows: &[Vec<f64>]) -> Result<Self, StatsError> {
        let games = rows.first().map_or(0, Vec::len);
        Self::new(
            (0..games)
                .map(|g| rows.iter().filter_map(|r| r.get(g).copied()).collect())
                .collect(),
        )
    }

    /// Per game, its runs' scores.
    pub fn games(&self) -> &[Vec<f64>] {
        &self.games
    }

    /// Runs over all games.
    pub fn runs(&self) -> usize {
        self.games.iter().map(Vec::len).sum()
    }

    fn all(&self) -> impl Iterator<Item = f64> + '_ {
        self.games.iter().flatten().copied()
    }

    fn game_means(&self) -> Vec<f64> {
        self.games.iter().map(|g| mean_of(g)).collect()
    }
}

fn mean_of(values: &[f64]) -> f64 {
    values.iter().sum::<f64>() / values.len() as f64
}

/// The median of `values` (the mean of the two middle ones for an even count), as numpy's.
///
/// # Panics
/// On no values or a NaN.
pub fn median_of(values: &[f64]) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(|a, b| a.partial_cmp(b).expect("no NaN"));
    let n = v.len();
    assert!(n > 0, "the median of nothing");
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

/// The `p` quantile (0 to 1) of sorted values, linearly between the two nearest ranks: numpy's
/// `percentile` with its default method, which arch's percentile intervals (and so rliable's)
/// use.
///
/// # Panics
/// On no values.
pub fn quantile(sorted: &[f64], p: f64) -> f64 {
    assert!(!sorted.is_empty(), "the quantile of nothing");
    let h = p.clamp(0.0, 1.0) * (sorted.len() - 1) as f64;
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    let (a, b, t) = (sorted[lo], sorted[hi], h - lo as f64);
    // numpy's lerp: from the nearer end, so that t = 1 gives b exactly.
    if t >= 0.5 {
        b - (b - a) * (1.0 - t)
    } else {
        a + (b - a) * t
    }
}

/// The mean of `values` with the lowest and the highest `proportion` of them left out (each
/// count rounded down): scipy's `trim_mean`.
///
/// # Panics
/// On no values left, or a NaN.
pub fn trimmed_mean(values: &[f64], proportion: f64) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(|a, b| a.partial_cmp(b).expect("no NaN"));
    let cut = (proportion * v.len() as f64) as usize;
    let kept = &v[cut..v.len() - cut];
    assert!(!kept.is_empty(), "nothing left to average");
    mean_of(kept)
}

/// The mean over games of each game's mean score (rliable's `aggregate_mean`): every game
/// weighs the same, however many runs it has.
pub fn mean(scores: &Scores) -> f64 {
    mean_of(&scores.game_means())
}

/// The median over games of each game's mean score (rliable's `aggregate_median`).
pub fn median(scores: &Scores) -> f64 {
    median_of(&scores.game_means())
}

/// The interquartile mean: the mean of the middle half of all runs' scores, pooled over games
/// (rliable's `aggregate_iqm`, a 25 % trimmed mean).
pub fn iqm(scores: &Scores) -> f64 {
    trimmed_mean(&scores.all().collect::<Vec<_>>(), 0.25)
}

/// How far the runs fall short of `gamma` on average, a score above `gamma` counting as
/// `gamma` (rliable's `aggregate_optimality_gap`; 1 is human level in human-normalised
/// scores). Lower is better.
pub fn optimality_gap(scores: &Scores, gamma: f64) -> f64 {
    let n = scores.runs() as f64;
    gamma - scores.all().map(|s| s.min(gamma)).sum::<f64>() / n
}

/// The fraction of all runs whose score is above `tau`: a point of the performance profile
/// (rliable's `score_distributions`).
pub fn run_score_distribution(scores: &Scores, tau: f64) -> f64 {
    scores.all().filter(|&s| s > tau).count() as f64 / scores.runs() as f64
}

/// The probability that a run of `x` scores higher than a run of `y` on the same game, ties
/// counting one half, averaged over games (rliable's `probability_of_improvement`: the
/// Mann-Whitney U statistic over `n_x n_y` per game). Games are matched by position.
pub fn probability_of_improvement(x: &Scores, y: &Scores) -> Result<f64, StatsError> {
    if x.games.len() != y.games.len() {
        return Err(StatsError::GameCount {
            x: x.games.len(),
            y: y.games.len(),
        });
    }
    Ok(poi(x, y))
}

fn poi(x: &Scores, y: &Scores) -> f64 {
    let per_game: Vec<f64> = x
        .games
        .iter()
        .zip(&y.games)
        .map(|(a, b)| {
            // Counted in halves, so the sum is exact.
            let halves: usize = a
                .iter()
                .flat_map(|&p| {
                    b.iter().map(move |&q| match p.partial_cmp(&q) {
                        Some(std::cmp::Ordering::Greater) => 2,
                        Some(std::cmp::Ordering::Equal) => 1,
                        _ => 0,
                    })
                })
                .sum();
            halves as f64 / (2 * a.len() * b.len()) as f64
        })
        .collect();
    mean_of(&per_game)
}

/// A statistic's value on the scores and its bootstrap confidence interval.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Interval {
    pub point: f64,
    pub lower: f64,
    pub upper: f64,
}

/// How intervals are estimated: `samples` stratified-bootstrap resamples drawn from `seed`,
/// percentile intervals covering `confidence` (0.95: from the 2.5th to the 97.5th
/// percentile).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bootstrap {
    pub samples: usize,
    pub seed: u64,
    pub confidence: f64,
}

impl Default for Bootstrap {
    /// 2,000 samples, seed 0, 95 %. rliable's default is 50,000 samples; at 2,000 an interval's
    /// ends move from seed to seed by about 1.5 % of its width (one standard deviation, on
    /// the fixture of docs/statistics.md), and the four aggregates of 130 runs take 20 ms.
    fn default() -> Self {
        Self {
            samples: 2000,
            seed: 0,
            confidence: 0.95,
        }
    }
}

impl Bootstrap {
    fn check(&self) -> Result<(), StatsError> {
        if self.samples == 0 {
            return Err(StatsError::NoSamples);
        }
        if !(self.confidence > 0.0 && self.confidence < 1.0) {
            return Err(StatsError::Confidence(self.confidence));
        }
        Ok(())
    }
}

/// The stratified bootstrap's percentile intervals of a statistic with several outputs.
///
/// Each sample resamples every set in `sets` on its own, and within each set every game's runs
/// with replacement, as many as the game has (rliable's `StratifiedBootstrap` for one set,
/// `StratifiedIndependentBootstrap` for several): the games stay, the seeds vary. `stat`
/// maps the (resampled) sets to its outputs, as many each time; the result holds, per output,
/// its value on `sets` and the interval's ends.
pub fn stratified_bootstrap(
    sets: &[&Scores],
    bootstrap: &Bootstrap,
    mut stat: impl FnMut(&[Scores]) -> Vec<f64>,
) -> Result<Vec<Interval>, StatsError> {
    bootstrap.check()?;
    let originals: Vec<Scores> = sets.iter().map(|s| (*s).clone()).collect();
    let points = stat(&originals);
    let mut draws: Vec<Vec<f64>> = vec![Vec::with_capacity(bootstrap.samples); points.len()];
    let mut rng = ChaCha8Rng::seed_from_u64(bootstrap.seed);
    let mut resampled = originals.clone();
    for _ in 0..bootstrap.samples {
        for (set, into) in originals.iter().zip(&mut resampled) {
            for (game, out) in set.games.iter().zip(&mut into.games) {
                for v in out.iter_mut() {
                    *v = game[rng.random_range(0..game.len())];
                }
            }
        }
        let values = stat(&resampled);
        assert_eq!(values.len(), points.len(), "a statistic of varying length");
        for (d, v) in draws.iter_mut().zip(values) {
            d.push(v);
        }
    }
    let alpha = (1.0 - bootstrap.confidence) / 2.0;
    Ok(points
        .into_iter()
        .zip(draws)
        .map(|(point, mut d)| {
            d.sort_by(|a, b| a.total_cmp(b));
            Interval {
                point,
                lower: quantile(&d, alpha),
                upper: quantile(&d, 1.0 - alpha),
            }
        })
        .collect())
}

/// The four aggregates of a report.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Aggregate {
    Mean,
    Median,
    Iqm,
    /// With gamma = 1 (human level).
    OptimalityGap,
}

impl Aggregate {
    /// In the order reports show them (rliable's).
    pub const ALL: [Aggregate; 4] = [
        Aggregate::Mean,
        Aggregate::Median,
        Aggregate::Iqm,
        Aggregate::OptimalityGap,
    ];

    /// Its name for people: "mean", "median", "IQM", "optimality gap".
    pub fn label(self) -> &'static str {
        match self {
            Self::Mean => "mean",
            Self::Median => "median",
            Self::Iqm => "IQM",
            Self::OptimalityGap => "optimality gap",
        }
    }

    /// Its key in files: `mean`, `median`, `iqm`, `optimality_gap`.
    pub fn key(self) -> &'static str {
        match self {
            Self::Mean => "mean",
            Self::Median => "median",
            Self::Iqm => "iqm",
            Self::OptimalityGap => "optimality_gap",
        }
    }

    /// Its value on `scores`.
    pub fn of(self, scores: &Scores) -> f64 {
        match self {
            Self::Mean => mean(scores),
            Self::Median => median(scores),
            Self::Iqm => iqm(scores),
            Self::OptimalityGap => optimality_gap(scores, 1.0),
        }
    }
}

/// The four [`Aggregate`]s with their intervals, in [`Aggregate::ALL`]'s order, from one
/// bootstrap (every aggregate of a sample computed on the same resample, as rliable's README
/// computes them).
pub fn aggregates(
    scores: &Scores,
    bootstrap: &Bootstrap,
) -> Result<Vec<(Aggregate, Interval)>, StatsError> {
    let intervals = stratified_bootstrap(&[scores], bootstrap, |s| {
        Aggregate::ALL.iter().map(|a| a.of(&s[0])).collect()
    })?;
    Ok(Aggregate::ALL.into_iter().zip(intervals).collect())
}

/// The performance profile at every `tau`: the fraction of runs above it, with its band.
pub fn performance_profile(
    scores: &Scores,
    taus: &[f64],
    bootstrap: &Bootstrap,
) -> Result<Vec<Interval>, StatsError> {
    stratified_bootstrap(&[scores], bootstrap, |s| {
        taus.iter()
            .map(|&t| run_score_distribution(&s[0], t))
            .collect()
    })
}

/// [`probability_of_improvement`] of `x` over `y` with its interval, the two resampled
/// independently.
pub fn probability_of_improvement_interval(
    x: &Scores,
    y: &Scores,
    bootstrap: &Bootstrap,
) -> Result<Interval, StatsError> {
    probability_of_improvement(x, y)?;
    let mut i = stratified_bootstrap(&[x, y], bootstrap, |s| vec![poi(&s[0], &s[1])])?;
    Ok(i.remove(0))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scores(games: &[&[f64]]) -> Scores {
        Scores::new(games.iter().map(|g| g.to_vec()).collect()).unwrap()
    }

    #[test]
    fn aggregates_of_a_small_matrix() {
        // Worked by hand: game means 2, 0.5, 10, 6; all runs sorted 0, 1, 1, 2, 3, 10, 10, 10.
        let s = scores(&[&[1.0, 3.0], &[0.0, 1.0], &[10.0, 10.0], &[2.0, 10.0]]);
        assert_eq!(mean(&s), (2.0 + 0.5 + 10.0 + 6.0) / 4.0);
        assert_eq!(median(&s), (2.0 + 6.0) / 2.0);
        // 8 runs: 2 cut at each end, the middle 4 are 1, 2, 3, 10.
        assert_eq!(iqm(&s), 4.0);
        // Clipped at 1: 1, 1, 0, 1, 1, 1, 1, 1.
        assert_eq!(optimality_gap(&s, 1.0), 1.0 - 7.0 / 8.0);
        assert_eq!(run_score_distribution(&s, 1.0), 5.0 / 8.0);
        assert_eq!(run_score_distribution(&s, -1.0), 1.0);
    }

    #[test]
    fn games_may_have_different_numbers_of_runs() {
        let s = scores(&[&[1.0], &[0.0, 2.0, 4.0]]);
        assert_eq!(s.runs(), 4);
        // Each game weighs the same in the mean and the median, each run in the IQM.
        assert_eq!(mean(&s), 1.5);
        assert_eq!(median(&s), 1.5);
        assert_eq!(iqm(&s), 1.5);
    }

    #[test]
    fn quantiles_and_trimmed_means_are_numpys_and_scipys() {
        let v = [1.0, 2.0, 4.0, 8.0];
        assert_eq!(quantile(&v, 0.0), 1.0);
        assert_eq!(quantile(&v, 1.0), 8.0);
        assert_eq!(quantile(&v, 0.5), 3.0);
        // np.percentile([1, 2, 4, 8], 90) = 6.8
        assert!((quantile(&v, 0.9) - 6.8).abs() < 1e-12);
        assert_eq!(quantile(&[5.0], 0.3), 5.0);
        // scipy.stats.trim_mean(range(10), 0.25) cuts 2 each end: mean of 2..=7.
        let r: Vec<f64> = (0..10).map(f64::from).collect();
        assert_eq!(trimmed_mean(&r, 0.25), 4.5);
        assert_eq!(trimmed_mean(&[3.0, 1.0, 2.0], 0.25), 2.0);
        assert_eq!(median_of(&[3.0, 1.0, 2.0]), 2.0);
    }

    #[test]
    fn probability_of_improvement_counts_ties_as_half() {
        let x = scores(&[&[1.0, 2.0], &[0.0, 0.0]]);
        let y = scores(&[&[1.0, 0.5, 3.0], &[0.0, 0.0]]);
        // Game 0: pairs (1>1? tie .5)(1>.5: 1)(1>3: 0)(2>1: 1)(2>.5: 1)(2>3: 0) = 3.5 / 6;
        // game 1: all ties, 1/2.
        let p = probability_of_improvement(&x, &y).unwrap();
        assert!((p - (3.5 / 6.0 + 0.5) / 2.0).abs() < 1e-15);
        let same = probability_of_improvement(&x, &x).unwrap();
        assert_eq!(same, 0.5);
        let one = scores(&[&[1.0]]);
        assert_eq!(
            probability_of_improvement(&x, &one),
            Err(StatsError::GameCount { x: 2, y: 1 })
        );
    }

    #[test]
    fn bad_scores_are_refused() {
        assert_eq!(Scores::new(vec![]), Err(StatsError::Empty));
        assert_eq!(
            Scores::new(vec![vec![1.0], vec![]]),
            Err(StatsError::NoRuns { game: 1 })
        );
        assert!(matches!(
            Scores::new(vec![vec![1.0, f64::NAN]]),
            Err(StatsError::NotFinite {
                game: 0,
                run: 1,
                ..
            })
        ));
        let s = scores(&[&[1.0]]);
        let none = Bootstrap {
            samples: 0,
            ..Bootstrap::default()
        };
        assert_eq!(aggregates(&s, &none), Err(StatsError::NoSamples));
        let wide = Bootstrap {
            confidence: 1.0,
            ..Bootstrap::default()
        };
        assert_eq!(aggregates(&s, &wide), Err(StatsError::Confidence(1.0)));
    }

    #[test]
    fn the_bootstrap_is_deterministic_and_covers_the_point() {
        let s = scores(&[
            &[0.1, 0.5, 0.9, 0.2],
            &[1.5, 2.0, 0.7, 1.1],
            &[0.0, 0.05, 0.3, 0.2],
        ]);
        let b = Bootstrap {
            samples: 500,
            seed: 7,
            confidence: 0.95,
        };
        let a = aggregates(&s, &b).unwrap();
        assert_eq!(a, aggregates(&s, &b).unwrap());
        let other = aggregates(&s, &Bootstrap { seed: 8, ..b }).unwrap();
        assert_ne!(a, other);
        for (agg, i) in &a {
            assert!(i.lower <= i.point && i.point <= i.upper, "{agg:?} {i:?}");
            assert!(i.lower < i.upper, "{agg:?} {i:?}");
        }
        // One run per game: every resample is the data, the interval a point.
        let one = scores(&[&[0.3], &[0.9]]);
        for (_, i) in aggregates(&one, &b).unwrap() {
            assert_eq!((i.lower, i.upper), (i.point, i.point));
        }
        let p = performance_profile(&s, &[-1.0, 0.5, 5.0], &b).unwrap();
        assert_eq!(
            p.iter().map(|i| i.point).collect::<Vec<_>>(),
            vec![1.0, 5.0 / 12.0, 0.0]
        );
        assert_eq!((p[0].lower, p[0].upper, p[2].upper), (1.0, 1.0, 0.0));
        let i = probability_of_improvement_interval(&s, &s, &b).unwrap();
        assert_eq!(i.point, 0.5);
        assert!(i.lower < 0.5 && i.upper > 0.5, "{i:?}");
    }
}
