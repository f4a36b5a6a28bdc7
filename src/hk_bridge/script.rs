//! Reset scripts: what the bridge does to get the knight from the Hall of Gods hub into a
//! fight, as a comma-separated list of steps (`--reset-script`):
//!
//! | step          | meaning |
//! |---------------|---------|
//! | `hub:SECS`    | wait until the log's last scene is the hub (a fight still running ends when the knight dies); not there after SECS: the reset fails (`not_ready`) |
//! | `wait:SECS`   | sleep |
//! | `tap:KEY`     | press KEY and release it 50 ms later |
//! | `fight:SECS`  | wait until the log shows a scene other than the hub (the fight loaded); not within SECS: the reset fails |
//!
//! The reference's sequence (OC-STORM `envs/hollow_knight/env_wrapper.py`) is the default:
//! wait 2 s in the hub, `w` (the knight stands up from the statue), 2.5 s, `w` (the statue's
//! menu), 1 s, `k` (confirm), then the fight's scene. On the bridge's first reset the knight is
//! already standing at the statue, so the first reset skips the stand-up
//! (`--first-reset-script`).

use super::keys::KeyName;
use std::time::Duration;

/// One step of a reset script.
#[derive(Debug, Clone, PartialEq)]
pub enum ResetStep {
    AwaitHub(Duration),
    Wait(Duration),
    Tap(KeyName),
    AwaitFight(Duration),
}

pub const DEFAULT_RESET: &str = "hub:45,wait:2,tap:w,wait:2.5,tap:w,wait:1,tap:k,fight:5";
pub const DEFAULT_FIRST_RESET: &str = "hub:45,tap:w,wait:1,tap:k,fight:5";

/// Parses `hub:45,wait:2,tap:w,...`; `none` is the empty script (the bridge then only
/// releases the keys and sends a frame).
pub fn parse_script(text: &str) -> Result<Vec<ResetStep>, String> {
    if text.trim() == "none" {
        return Ok(Vec::new());
    }
    text.split(',')
        .map(|step| {
            let step = step.trim();
            let (kind, arg) = step
                .split_once(':')
                .ok_or_else(|| format!("reset step `{step}` is not KIND:VALUE"))?;
            let secs = || -> Result<Duration, String> {
                let s: f64 = arg.trim().parse().map_err(|_| {
                    format!("reset step `{step}`: `{arg}` is not a number of seconds")
                })?;
                if !(0.0..=3600.0).contains(&s) {
                    return Err(format!("reset step `{step}`: {s} s is outside 0..=3600"));
                }
                Ok(Duration::from_secs_f64(s))
            };
            Ok(match kind.trim() {
                "hub" => ResetStep::AwaitHub(secs()?),
                "wait" => ResetStep::Wait(secs()?),
                "fight" => ResetStep::AwaitFight(secs()?),
                "tap" => ResetStep::Tap(
                    KeyName::parse(arg).map_err(|e| format!("reset step `{step}`: {e}"))?,
                ),
                other => {
                    return Err(format!(
                        "reset step `{step}`: unknown kind `{other}` (hub, wait, tap, fight)"
                    ));
                }
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_scripts_parse() {
        let s = parse_script(DEFAULT_RESET).unwrap();
        assert_eq!(s.len(), 8);
        assert_eq!(s[0], ResetStep::AwaitHub(Duration::from_secs(45)));
        assert_eq!(s[3], ResetStep::Wait(Duration::from_millis(2500)));
        assert_eq!(s[6], ResetStep::Tap(KeyName::Char('k')));
        assert_eq!(s[7], ResetStep::AwaitFight(Duration::from_secs(5)));
        assert_eq!(parse_script(DEFAULT_FIRST_RESET).unwrap().len(), 5);
        assert_eq!(parse_script(" none ").unwrap(), []);
    }

    #[test]
    fn bad_steps_are_clear_errors() {
        for (text, needle) in [
            ("wait", "not KIND:VALUE"),
            ("wait:x", "not a number"),
            ("wait:-1", "outside"),
            ("tap:pgup", "unknown key"),
            ("jump:1", "unknown kind"),
            ("", "not KIND:VALUE"),
        ] {
            let e = parse_script(text).unwrap_err();
            assert!(e.contains(needle), "{text}: {e}");
        }
    }
}
