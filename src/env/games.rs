//! The Atari games octorm knows by name (ALE's ROM names of the ROMs the `ale` crate bundles),
//! and the Atari 100k random and human scores that normalise a game's score.
//!
//! The list is here, outside the `atari` adapter, so that config validation can name the
//! accepted games in any build; the adapter maps the same list onto its bundled ROMs with
//! `atari_games!`.

/// Calls `$then! { "rom_name" => BundledRomVariant, ... }` with every game, so the names are
/// written once for both the plain list and the adapter's ROM lookup (whose `BundledRom` type
/// exists only with the `atari` feature).
///
/// Names are ALE's ROM names, which ALE 0.6 also uses (from the file name) to pick the game's
/// reward, lives and terminal rules.
macro_rules! atari_games {
    ($then:ident) => {
        $then! {
            "adventure" => Adventure, "air_raid" => AirRaid, "alien" => Alien, "amidar" => Amidar,
            "assault" => Assault, "asterix" => Asterix, "asteroids" => Asteroids,
            "atlantis" => Atlantis, "bank_heist" => BankHeist, "battle_zone" => BattleZone,
            "beam_rider" => BeamRider, "berzerk" => Berzerk, "bowling" => Bowling,
            "boxing" => Boxing, "breakout" => Breakout, "carnival" => Carnival,
            "centipede" => Centipede, "chopper_command" => ChopperCommand,
            "crazy_climber" => CrazyClimber, "defender" => Defender, "demon_attack" => DemonAttack,
            "double_dunk" => DoubleDunk, "elevator_action" => ElevatorAction, "enduro" => Enduro,
            "fishing_derby" => FishingDerby, "freeway" => Freeway, "frostbite" => Frostbite,
            "gopher" => Gopher, "gravitar" => Gravitar, "hero" => Hero, "ice_hockey" => IceHockey,
            "jamesbond" => JamesBond, "journey_escape" => JourneyEscape, "kaboom" => Kaboom,
            "kangaroo" => Kangaroo, "krull" => Krull, "kung_fu_master" => KungFuMaster,
            "montezuma_revenge" => MontezumaRevenge, "ms_pacman" => MsPacman,
            "name_this_game" => NameThisGame, "phoenix" => Phoenix, "pitfall" => Pitfall,
            "pong" => Pong, "pooyan" => Pooyan, "private_eye" => PrivateEye, "qbert" => QBert,
            "riverraid" => RiverRaid, "road_runner" => RoadRunner, "robotank" => RoboTank,
            "seaquest" => Seaquest, "skiing" => Skiing, "space_invaders" => SpaceInvaders,
            "star_gunner" => StarGunner, "tennis" => Tennis, "time_pilot" => TimePilot,
            "tutankham" => Tutankham, "up_n_down" => UpNDown, "venture" => Venture,
            "video_pinball" => VideoPinball, "wizard_of_wor" => WizardOfWor,
            "yars_revenge" => YarsRevenge, "zaxxon" => Zaxxon,
        }
    };
}
// Without the feature no adapter maps the names to ROMs.
#[cfg_attr(not(feature = "atari"), allow(unused_imports))]
pub(crate) use atari_games;

macro_rules! names {
    ($($name:literal => $variant:ident),* $(,)?) => {
        const GAMES: &[&str] = &[$($name),*];
    };
}
atari_games!(names);

/// The Atari games whose ROMs ship with the binary (built with the `atari` feature).
pub fn known_games() -> &'static [&'static str] {
    GAMES
}

/// Whether `name` is one of [`known_games`].
pub fn is_known_game(name: &str) -> bool {
    GAMES.contains(&name)
}

static SCORES: &str = include_str!("../../data/atari100k_scores.csv");

/// `(random, human)` scores of an Atari 100k game (the human-normalised score's ends), from
/// `data/atari100k_scores.csv`.
pub fn reference_scores(rom: &str) -> Option<(f64, f64)> {
    scores_in(SCORES, rom)
}

/// `(random, human)` of `rom` in a `rom,random,human` CSV (lines with `#` are comments, the
/// first other line the header).
pub(crate) fn scores_in(csv: &str, rom: &str) -> Option<(f64, f64)> {
    csv.lines()
        .filter(|l| !l.starts_with('#'))
        .skip(1)
        .find_map(|l| {
            let mut f = l.split(',');
            (f.next()? == rom).then(|| Some((f.next()?.parse().ok()?, f.next()?.parse().ok()?)))?
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_unique_and_include_the_atari_100k_games() {
        for (i, name) in GAMES.iter().enumerate() {
            assert!(!GAMES[..i].contains(name), "{name} twice");
        }
        for name in ["pong", "ms_pacman", "breakout", "up_n_down"] {
            assert!(is_known_game(name), "{name}");
        }
        assert!(!is_known_game("pongg"));
    }

    #[test]
    fn reference_scores_are_read() {
        assert_eq!(reference_scores("pong"), Some((-21.0, 15.0)));
        assert_eq!(reference_scores("ms_pacman"), Some((307.0, 6952.0)));
        assert_eq!(reference_scores("nope"), None);
    }
}
