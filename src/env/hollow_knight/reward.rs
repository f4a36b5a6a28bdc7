//! Reward, life loss and episode end from the mod's events, as the OC-STORM reference computes
//! them (`envs/hollow_knight/env_wrapper.py`, `HKEnv.parse_log_line` and `HKEnv.step`).
//!
//! Per step, over the events logged since the previous step, in order:
//!
//! - `EnemyHealthChange{name, delta}` with `delta < 0` (the enemy was hit):
//!   `reward += -delta / nail_damage * weight`, where `nail_damage` is 32 in the reference
//!   (its `attack_normalize_factor`: the nail damage of its charm set-up, so one nail hit on the
//!   boss is about +1) and `weight` is 1.0 for the boss's own parts (the table in
//!   [`major_enemies`]) and 0.3 for any other enemy (minions). `delta >= 0` (an enemy healing,
//!   a new phase) gives nothing.
//! - `Heal{hp, amount}`: `reward += 2 * amount` (the reference's `2 * amount /
//!   healing_normalize_factor` with the factor 1), and the player's health becomes `hp`.
//! - `DamageTaken{hp}`: no reward; the step is a life loss (stored by the replay buffer as a
//!   termination, docs/method.md section 7), and the player's health becomes `hp`.
//! - `SceneChanged{scene}` with `scene` the boss hub (`GG_Workshop`): the fight is over, the
//!   step terminates the episode; it is a win when the player's health is above 0.
//! - `EnableEnemy` and unknown events: nothing.
//!
//! The reference also computes a 0.01 penalty for releasing attack or spell but leaves it out
//! of the reward (`reward = 0` with `reward = -action_penalty` commented out); so does this.

use super::events::Event;
use std::collections::HashSet;

/// The reference's `attack_normalize_factor`.
pub const NAIL_DAMAGE: f64 = 32.0;
/// The reference's weight of an enemy that is not the boss.
pub const MINOR_ENEMY_WEIGHT: f64 = 0.3;
/// The reward per mask healed (the reference's `2 * amount`).
pub const HEAL_REWARD: f64 = 2.0;
/// The Hall of Gods hub every boss fight starts from and returns to.
pub const HUB_SCENE: &str = "GG_Workshop";

/// The reference's bosses (`RewardScaler`): the boss id and the names of the enemies that
/// are the boss itself (weight 1); everything else in the fight is a minor enemy.
const BOSSES: &[(&str, &[&str])] = &[
    ("GodTamer", &["Lobster"]),
    ("HornetProtector", &["Hornet Boss 1"]),
    ("HornetSentinel", &["Hornet Boss 2"]),
    ("MegaMossCharger", &["Mega Moss Charger"]),
    (
        "MantisLords",
        &["Mantis Lord", "Mantis Lord S1", "Mantis Lord S2"],
    ),
    (
        "BattleSisters",
        &[
            "Mantis Lord",
            "Mantis Lord S1",
            "Mantis Lord S2",
            "Mantis Lord S3",
        ],
    ),
    ("MageLord", &["Mage Lord", "Mage Lord Phase2"]),
    ("Mawlek", &["Mawlek Body"]),
    ("HKPrime", &["HK Prime"]),
    ("GrimmBoss", &["Grimm Boss"]),
    ("FlukeMother", &["Fluke Mother"]),
];

/// Other names people use for the bosses (the paper's table says "Pure Vessel").
const ALIASES: &[(&str, &str)] = &[("PureVessel", "HKPrime"), ("BroodingMawlek", "Mawlek")];

fn squash(name: &str) -> String {
    name.chars()
        .filter(|c| c.is_ascii_alphanumeric())
        .map(|c| c.to_ascii_lowercase())
        .collect()
}

/// The reference's boss ids, in table order.
pub fn known_bosses() -> Vec<&'static str> {
    BOSSES.iter().map(|(id, _)| *id).collect()
}

/// The enemies that count fully for `boss` (`Mawlek`, `Mantis Lords`, `Pure Vessel`: case,
/// spaces and punctuation do not matter), or `None` for a boss the reference does not list.
pub fn major_enemies(boss: &str) -> Option<&'static [&'static str]> {
    let key = squash(boss);
    let key = ALIASES
        .iter()
        .find(|(alias, _)| squash(alias) == key)
        .map_or(key, |(_, id)| squash(id));
    BOSSES
        .iter()
        .find(|(id, _)| squash(id) == key)
        .map(|(_, names)| *names)
}

/// The constants of the reward terms.
#[derive(Debug, Clone, PartialEq)]
pub struct RewardTerms {
    pub nail_damage: f64,
    pub minor_enemy_weight: f64,
    pub heal_reward: f64,
    pub hub_scene: String,
    /// Enemies weighted 1.
    pub major_enemies: HashSet<String>,
}

impl RewardTerms {
    /// The reference's constants for `boss`'s major enemies.
    pub fn reference(major_enemies: &[&str]) -> Self {
        Self {
            nail_damage: NAIL_DAMAGE,
            minor_enemy_weight: MINOR_ENEMY_WEIGHT,
            heal_reward: HEAL_REWARD,
            hub_scene: HUB_SCENE.to_string(),
            major_enemies: major_enemies.iter().map(|s| s.to_string()).collect(),
        }
    }
}

/// What one step's events amount to.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepOutcome {
    pub reward: f64,
    /// The player was hit at least once.
    pub life_lost: bool,
    /// The scene went back to the hub: the fight is over.
    pub fight_over: bool,
    /// The player's health after the step's events.
    pub hp: i64,
}

/// Turns each step's events into a [`StepOutcome`], tracking the player's health.
#[derive(Debug, Clone)]
pub struct Scorer {
    terms: RewardTerms,
    hp: i64,
}

impl Scorer {
    pub fn new(terms: RewardTerms) -> Self {
        Self { terms, hp: 0 }
    }

    pub fn terms(&self) -> &RewardTerms {
        &self.terms
    }

    /// Starts an episode with the player at `hp` (the reference assumes 9 masks).
    pub fn start(&mut self, hp: i64) {
        self.hp = hp;
    }

    pub fn hp(&self) -> i64 {
        self.hp
    }

    /// Scores one step's events.
    pub fn score(&mut self, events: &[Event]) -> StepOutcome {
        let t = &self.terms;
        let mut out = StepOutcome::default();
        for e in events {
            match e {
                Event::EnemyHealthChange { name, delta, .. } if *delta < 0 => {
                    let weight = if t.major_enemies.contains(name) {
                        1.0
                    } else {
                        t.minor_enemy_weight
                    };
                    out.reward += -(*delta as f64) / t.nail_damage * weight;
                }
                Event::Heal { hp, amount } => {
                    out.reward += t.heal_reward * *amount as f64;
                    self.hp = *hp;
                }
                Event::DamageTaken { hp, .. } => {
                    out.life_lost = true;
                    self.hp = *hp;
                }
                Event::SceneChanged { scene } if *scene == t.hub_scene => out.fight_over = true,
                _ => {}
            }
        }
        out.hp = self.hp;
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hit(name: &str, delta: i64) -> Event {
        Event::EnemyHealthChange {
            name: name.into(),
            hp: 100,
            delta,
        }
    }

    #[test]
    fn boss_names_are_found_loosely() {
        assert_eq!(major_enemies("Mawlek"), Some(&["Mawlek Body"][..]));
        assert_eq!(major_enemies("Pure Vessel"), Some(&["HK Prime"][..]));
        assert_eq!(major_enemies("mantis lords").map(<[_]>::len), Some(3));
        assert_eq!(major_enemies("God Tamer"), Some(&["Lobster"][..]));
        assert_eq!(major_enemies("Radiance"), None);
    }

    #[test]
    fn each_term_matches_the_reference() {
        let mut s = Scorer::new(RewardTerms::reference(&["Mawlek Body"]));
        s.start(9);
        // A nail hit on the boss: 32 / 32 = 1; on a minion 0.3; healing enemies nothing.
        let o = s.score(&[
            hit("Mawlek Body", -32),
            hit("Mawlek Head", -32),
            hit("x", 5),
        ]);
        assert!((o.reward - 1.3).abs() < 1e-9, "{o:?}");
        assert!(!o.life_lost && !o.fight_over);
        // Damage: no reward, a life loss, health tracked.
        let o = s.score(&[Event::DamageTaken { hp: 7, damage: -2 }]);
        assert_eq!((o.reward, o.life_lost, o.hp), (0.0, true, 7));
        // A heal of one mask: +2.
        let o = s.score(&[Event::Heal { hp: 8, amount: 1 }]);
        assert_eq!((o.reward, o.hp), (2.0, 8));
        // Other scenes do not end the fight; the hub does.
        let scene = |s: &str| Event::SceneChanged { scene: s.into() };
        assert!(!s.score(&[scene("GG_Mawlek")]).fight_over);
        let o = s.score(&[scene("GG_Workshop")]);
        assert!(o.fight_over && o.hp == 8);
    }
}
