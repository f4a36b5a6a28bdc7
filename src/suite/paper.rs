//! What a suite's scores are set beside: the OC-STORM paper's Atari 100k table
//! (`data/atari100k_paper.csv`: its own methods and the published methods it compares with,
//! a mean score per game), and the random and human scores that make a game's score
//! human-normalised, in two versions: the standard table of the Atari 100k literature
//! (`data/atari100k_standard_scores.csv`) and the paper's rounded copy of it
//! (`data/atari100k_scores.csv`, what `octorm eval` uses).

use crate::env::games;
use std::collections::BTreeMap;
use std::sync::OnceLock;

static PAPER: &str = include_str!("../../data/atari100k_paper.csv");
static STANDARD: &str = include_str!("../../data/atari100k_standard_scores.csv");

/// A method of the paper's table: its column in `data/atari100k_paper.csv`, its name, and the
/// paper's own HNS mean and median for it (in %, as printed).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Method {
    pub key: &'static str,
    pub label: &'static str,
    pub printed_mean: f64,
    pub printed_median: f64,
}

/// Every method of the paper's tables, its own first (Table 1), then those it compares with
/// (the appendix's table, other papers' published scores).
pub const METHODS: [Method; 12] = [
    method("oc_storm", "OC-STORM", 134.8, 43.8),
    method("storm", "STORM", 114.2, 42.5),
    method("sam2_oc_storm", "SAM2-OC STORM", 124.6, 35.0),
    method("focus_storm", "FOCUS STORM", 107.2, 35.5),
    // The paper's own DreamerV3 runs, in the lightweight configuration of its Table 1.
    method("dreamerv3", "DreamerV3 (lightweight)", 106.6, 33.2),
    method("cutie_oc_dreamerv3", "Cutie-OC DreamerV3", 119.4, 42.6),
    // DreamerV3 as Hafner et al. (2023) report it.
    method("dreamerv3_paper", "DreamerV3", 128.2, 48.7),
    method("spr", "SPR", 61.6, 39.6),
    method("iris", "IRIS", 104.6, 28.9),
    method("twm", "TWM", 95.6, 50.5),
    method("delta_iris", "Δ-IRIS", 138.3, 59.4),
    method("diamond", "DIAMOND", 145.9, 37.3),
];

const fn method(key: &'static str, label: &'static str, mean: f64, median: f64) -> Method {
    Method {
        key,
        label,
        printed_mean: mean,
        printed_median: median,
    }
}

/// The columns a report's Markdown table shows (the CSV and JSON have every method): the
/// paper's method, its baseline, and the two best-known published world models.
pub const REPORT_METHODS: [&str; 4] = ["oc_storm", "storm", "dreamerv3_paper", "diamond"];

/// The method with this column key.
pub fn method_by_key(key: &str) -> Option<&'static Method> {
    METHODS.iter().find(|m| m.key == key)
}

/// The paper's table: per game (ROM name, in the table's order), one score per [`METHODS`]
/// entry.
pub struct PaperTable {
    pub games: Vec<String>,
    pub scores: BTreeMap<String, Vec<f64>>,
}

impl PaperTable {
    /// The paper's score of `rom` for `method` (a [`Method::key`]).
    pub fn score(&self, rom: &str, method: &str) -> Option<f64> {
        let i = METHODS.iter().position(|m| m.key == method)?;
        self.scores.get(rom).map(|s| s[i])
    }
}

/// `data/atari100k_paper.csv`, read once.
pub fn paper_table() -> &'static PaperTable {
    static TABLE: OnceLock<PaperTable> = OnceLock::new();
    TABLE.get_or_init(|| {
        let mut lines = PAPER.lines().filter(|l| !l.starts_with('#'));
        let header: Vec<&str> = lines.next().expect("a header").split(',').collect();
        // The columns are matched by name so the file's order may change.
        let index: Vec<usize> = METHODS
            .iter()
            .map(|m| {
                header
                    .iter()
                    .position(|h| *h == m.key)
                    .unwrap_or_else(|| panic!("atari100k_paper.csv lacks {}", m.key))
            })
            .collect();
        let mut games = Vec::new();
        let mut scores = BTreeMap::new();
        for line in lines.filter(|l| !l.trim().is_empty()) {
            let f: Vec<&str> = line.split(',').collect();
            let row = index
                .iter()
                .map(|&i| f[i].parse().expect("a number"))
                .collect();
            games.push(f[0].to_string());
            scores.insert(f[0].to_string(), row);
        }
        PaperTable { games, scores }
    })
}

/// Which random and human scores normalise a game's score.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Normalisation {
    /// The standard table of the Atari 100k literature (Pong -20.7 / 14.6).
    #[default]
    Standard,
    /// The OC-STORM paper's rounded copy (Pong -21 / 15).
    Paper,
}

impl Normalisation {
    /// `(random, human)` of an Atari 100k game; `None` for other games.
    pub fn scores(self, rom: &str) -> Option<(f64, f64)> {
        match self {
            Self::Standard => standard_scores(rom),
            Self::Paper => games::reference_scores(rom),
        }
    }

    /// `(score - random) / (human - random)`, for an Atari 100k game.
    pub fn normalise(self, rom: &str, score: f64) -> Option<f64> {
        self.scores(rom).map(|(r, h)| (score - r) / (h - r))
    }

    /// The file the scores come from.
    pub fn file(self) -> &'static str {
        match self {
            Self::Standard => "data/atari100k_standard_scores.csv",
            Self::Paper => "data/atari100k_scores.csv",
        }
    }

    /// Its name in reports and files: `standard` or `paper`.
    pub fn key(self) -> &'static str {
        match self {
            Self::Standard => "standard",
            Self::Paper => "paper",
        }
    }

    /// What it is, for people.
    pub fn describe(self) -> &'static str {
        match self {
            Self::Standard => "the standard Atari random and human scores",
            Self::Paper => "the OC-STORM paper's rounded random and human scores",
        }
    }
}

/// `(random, human)` from `data/atari100k_standard_scores.csv`.
pub fn standard_scores(rom: &str) -> Option<(f64, f64)> {
    games::scores_in(STANDARD, rom)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::suite::stats::{Scores, mean, median};

    /// The HNS mean and median of a method's per-game scores, in %.
    fn aggregates(key: &str, norm: Normalisation) -> (f64, f64) {
        let t = paper_table();
        let hns: Vec<Vec<f64>> = t
            .games
            .iter()
            .map(|g| vec![norm.normalise(g, t.score(g, key).unwrap()).unwrap()])
            .collect();
        let s = Scores::new(hns).unwrap();
        (100.0 * mean(&s), 100.0 * median(&s))
    }

    #[test]
    fn the_paper_table_gives_the_papers_aggregates() {
        let t = paper_table();
        assert_eq!(t.games.len(), 26);
        assert_eq!(t.score("pong", "oc_storm"), Some(21.0));
        assert_eq!(t.score("up_n_down", "dreamerv3_paper"), Some(49456.0));
        assert_eq!(t.score("krull", "diamond"), Some(8610.0));
        assert_eq!(t.score("pong", "nope"), None);
        // The paper's own methods reproduce its HNS rows from its rounded scores; the published
        // methods' rows were copied from their papers, which computed them from unrounded
        // scores (and some with the standard table), so they agree within a point.
        for m in &METHODS {
            let (mean, median) = aggregates(m.key, Normalisation::Paper);
            let close = if ["oc_storm", "storm", "dreamerv3"].contains(&m.key) {
                0.05
            } else {
                1.0
            };
            assert!((mean - m.printed_mean).abs() <= close, "{} {mean}", m.key);
            assert!(
                (median - m.printed_median).abs() <= close,
                "{} {median}",
                m.key
            );
        }
    }

    #[test]
    fn both_normalisations_cover_the_26_games() {
        for g in &paper_table().games {
            let (r, h) = Normalisation::Standard.scores(g).unwrap();
            let (pr, ph) = Normalisation::Paper.scores(g).unwrap();
            // The paper's table rounds the standard one to whole points.
            assert!((r - pr).abs() <= 0.5 && (h - ph).abs() <= 0.5, "{g}");
        }
        assert_eq!(standard_scores("pong"), Some((-20.7, 14.6)));
        assert_eq!(Normalisation::Paper.scores("pong"), Some((-21.0, 15.0)));
        assert_eq!(Normalisation::Standard.normalise("catch", 1.0), None);
        let hns = Normalisation::Standard.normalise("pong", 14.6).unwrap();
        assert!((hns - 1.0).abs() < 1e-12);
        for k in REPORT_METHODS {
            assert!(method_by_key(k).is_some(), "{k}");
        }
    }
}
