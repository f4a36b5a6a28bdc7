//! `octorm hk-bridge`: the game side of Hollow Knight training. The arguments are validated
//! into [`Plan`] first (address, token, key map, scripts, sizes), so a bad flag is an error
//! before anything is opened; then [`crate::hk_bridge::session`] finds the window, opens the
//! keyboard, follows the log and binds the listener, and [`crate::hk_bridge::server::Bridge`]
//! serves until Ctrl-C (exit code 130, every key released). This file prints what was opened.

use crate::env::hollow_knight::protocol::{FrameEncoding, MAX_FRAME_SIDE, MAX_KEYS};
use crate::hk_bridge::capture::Crop;
use crate::hk_bridge::keys::parse_key_map;
use crate::hk_bridge::script::parse_script;
use crate::hk_bridge::session::Plan;
use anyhow::{Context, bail};
use clap::Args;
use std::net::ToSocketAddrs;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

/// `octorm hk-bridge`; every flag is checked before the bridge listens.
#[derive(Debug, Args)]
pub struct HkBridgeArgs {
    /// Address to listen on. Anything but a loopback address needs --token or --token-file;
    /// open only this port to the training machine (the connection is not encrypted).
    #[arg(long, value_name = "ADDR", default_value = "127.0.0.1:7799")]
    pub listen: String,
    /// The shared token the trainer must send (its `env.token`).
    #[arg(long, value_name = "TOKEN", conflicts_with = "token_file")]
    pub token: Option<String>,
    /// A file holding the shared token (its contents, trimmed; the trainer's `env.token_file`).
    #[arg(long, value_name = "FILE")]
    pub token_file: Option<PathBuf>,
    /// The game window: the first window whose title is this, or else contains it
    /// (case-insensitive).
    #[arg(long, value_name = "TITLE", default_value = "Hollow Knight")]
    pub window: String,
    /// The event mod's log (default on Windows: %USERPROFILE%\AppData\LocalLow\Team
    /// Cherry\Hollow Knight\custom_log.log; required elsewhere).
    #[arg(long, value_name = "FILE")]
    pub log: Option<PathBuf>,
    /// Agent steps per second the bridge paces itself to (the paper: 9).
    #[arg(long, default_value_t = 9.0)]
    pub fps: f64,
    /// Pixels cut from the captured window's sides (title bar, borders): LEFT,TOP,RIGHT,BOTTOM.
    #[arg(long, value_name = "L,T,R,B", default_value = "0,0,0,0")]
    pub crop: String,
    /// Frame size sent, WIDTHxHEIGHT (default: the cropped window's size at start; the
    /// reference's client area is 1275x711). Captures of another size are resized.
    #[arg(long, value_name = "WxH")]
    pub size: Option<String>,
    /// How frames are sent: rgb8 (raw, fastest on a LAN) or png (smaller, slower to encode).
    #[arg(long, default_value = "rgb8", value_parser = ["rgb8", "png"])]
    pub encoding: String,
    /// The key held for each bit of a step's mask, bit 0 first: letters, digits, up, down,
    /// left, right, space, enter, escape, tab, shift, ctrl, alt. The trainer needs 8 (W A S D
    /// J K L I: up, left, down, right, attack, jump, dash, spell, as bound in the game).
    #[arg(long, value_name = "KEYS", default_value = "w,a,s,d,j,k,l,i")]
    pub keys: String,
    /// The boss being fought, announced to the trainer (Mawlek, HornetProtector, MantisLords,
    /// MageLord, GodTamer, HKPrime).
    #[arg(long, default_value = "Mawlek")]
    pub boss: String,
    /// Seconds without a Step during a fight after which every key is released and the
    /// episode is truncated.
    #[arg(long, value_name = "SECS", default_value_t = 3.0)]
    pub watchdog: f64,
    /// The player's health when a fight starts (masks).
    #[arg(long, default_value_t = 9)]
    pub max_hp: i64,
    /// The hub scene: the log's change back to it ends a fight.
    #[arg(long, value_name = "SCENE", default_value = "GG_Workshop")]
    pub hub: String,
    /// How a reset gets from the hub into a fight, after the first: steps `hub:SECS` (wait for
    /// the hub), `wait:SECS`, `tap:KEY`, `fight:SECS` (wait for the fight's scene), or `none`.
    #[arg(
        long,
        value_name = "STEPS",
        default_value = crate::hk_bridge::script::DEFAULT_RESET
    )]
    pub reset_script: String,
    /// The first reset's script (the knight already stands at the statue).
    #[arg(
        long,
        value_name = "STEPS",
        default_value = crate::hk_bridge::script::DEFAULT_FIRST_RESET
    )]
    pub first_reset_script: String,
    /// Capture one frame into this PNG, print its size and exit (to check the window and
    /// --crop before training).
    #[arg(long, value_name = "FILE")]
    pub snapshot: Option<PathBuf>,
}

/// Where the event mod writes its log on Windows (the reference: `%APPDATA%` with `Roaming`
/// replaced by `LocalLow`).
fn default_log() -> Option<PathBuf> {
    if !cfg!(windows) {
        return None;
    }
    let home = std::env::var_os("USERPROFILE")?;
    Some(
        PathBuf::from(home)
            .join("AppData")
            .join("LocalLow")
            .join("Team Cherry")
            .join("Hollow Knight")
            .join("custom_log.log"),
    )
}

fn parse_size(text: &str) -> anyhow::Result<(u32, u32)> {
    let parsed = text
        .split_once(['x', 'X'])
        .and_then(|(w, h)| Some((w.trim().parse::<u32>().ok()?, h.trim().parse::<u32>().ok()?)));
    match parsed {
        Some((w, h)) if (1..=MAX_FRAME_SIDE).contains(&w) && (1..=MAX_FRAME_SIDE).contains(&h) => {
            Ok((w, h))
        }
        _ => bail!("--size `{text}`: expected WIDTHxHEIGHT, each 1..={MAX_FRAME_SIDE}"),
    }
}

/// Checks every argument; nothing is opened yet.
pub fn plan(args: &HkBridgeArgs) -> anyhow::Result<Plan> {
    let listen = args
        .listen
        .to_socket_addrs()
        .with_context(|| format!("--listen `{}` is not an address (HOST:PORT)", args.listen))?
        .next()
        .with_context(|| format!("--listen `{}` resolves to no address", args.listen))?;
    let token = match (&args.token, &args.token_file) {
        (Some(t), _) if t.trim().is_empty() => bail!("--token is empty"),
        (Some(t), _) => Some(t.clone()),
        (None, Some(path)) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read --token-file {}", path.display()))?;
            let t = text.trim();
            if t.is_empty() {
                bail!("--token-file {} is empty", path.display());
            }
            Some(t.to_string())
        }
        (None, None) => None,
    };
    if token.is_none() && !listen.ip().is_loopback() {
        bail!(
            "--listen {listen} is reachable from other machines, so the bridge needs a shared \
             token: give --token-file FILE (or --token TOKEN) and the same token to the trainer \
             (env.token_file or env.token)"
        );
    }
    let log = match (&args.log, default_log()) {
        (Some(p), _) => p.clone(),
        (None, Some(p)) => p,
        (None, None) => bail!(
            "--log FILE is needed: the event mod's custom_log.log (on Windows it defaults to \
             the game's LocalLow folder)"
        ),
    };
    if !(args.fps.is_finite() && args.fps > 0.0 && args.fps <= 1000.0) {
        bail!("--fps {} is outside (0, 1000]", args.fps);
    }
    if !(args.watchdog.is_finite() && args.watchdog > 0.0 && args.watchdog <= 3600.0) {
        bail!("--watchdog {} is outside (0, 3600] seconds", args.watchdog);
    }
    if args.max_hp <= 0 {
        bail!("--max-hp {} must be positive", args.max_hp);
    }
    let crop = Crop::parse(&args.crop).map_err(|e| anyhow::anyhow!("--crop {e}"))?;
    let size = args.size.as_deref().map(parse_size).transpose()?;
    let encoding = match args.encoding.as_str() {
        "png" => FrameEncoding::Png,
        _ => FrameEncoding::Rgb8,
    };
    let keys = parse_key_map(&args.keys, MAX_KEYS).map_err(|e| anyhow::anyhow!("--keys: {e}"))?;
    let reset =
        parse_script(&args.reset_script).map_err(|e| anyhow::anyhow!("--reset-script: {e}"))?;
    let first_reset = parse_script(&args.first_reset_script)
        .map_err(|e| anyhow::anyhow!("--first-reset-script: {e}"))?;
    if args.window.trim().is_empty() {
        bail!("--window is empty");
    }
    Ok(Plan {
        listen,
        token,
        window: args.window.clone(),
        log,
        fps: args.fps,
        crop,
        size,
        encoding,
        keys,
        boss: args.boss.clone(),
        watchdog: Duration::from_secs_f64(args.watchdog),
        max_hp: args.max_hp,
        hub: args.hub.clone(),
        reset,
        first_reset,
        snapshot: args.snapshot.clone(),
    })
}

pub fn run(args: HkBridgeArgs) -> anyhow::Result<ExitCode> {
    // A build without the game side says so before it asks for anything else (`--log`).
    if !cfg!(feature = "bridge") {
        bail!(NO_BRIDGE);
    }
    let plan = plan(&args)?;
    serve(plan)
}

const NO_BRIDGE: &str = "this octorm was built without the `bridge` feature (window capture and \
     key events); build the game side with `cargo build --release --features bridge`";

#[cfg(not(feature = "bridge"))]
fn serve(_plan: Plan) -> anyhow::Result<ExitCode> {
    bail!(NO_BRIDGE)
}

#[cfg(feature = "bridge")]
fn serve(plan: Plan) -> anyhow::Result<ExitCode> {
    use crate::hk_bridge::session::{self, Opened};
    use std::io::Write;

    let ready = match session::open(&plan)? {
        Opened::Snapshot {
            path,
            width,
            height,
            source,
        } => {
            println!("{}: {width}x{height} from the {source}", path.display());
            return Ok(ExitCode::SUCCESS);
        }
        Opened::Ready(ready) => ready,
    };
    let game = &ready.game;
    println!(
        "octorm hk-bridge: listening on {} for the trainer; the {}, {}x{} {} frames at {} steps/s, keys {}, boss {}, log {}{}",
        ready.local,
        ready.source,
        game.width,
        game.height,
        game.encoding,
        game.fps,
        game.keys.join(" "),
        game.boss,
        plan.log.display(),
        if plan.token.is_some() {
            ", token required"
        } else {
            ""
        }
    );
    std::io::stdout().flush()?;
    ready.serve()?;
    println!("octorm hk-bridge: stopped (Ctrl-C); every key released");
    Ok(ExitCode::from(130))
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    fn args(extra: &[&str]) -> anyhow::Result<Plan> {
        let mut argv = vec!["octorm", "hk-bridge", "--log", "x.log"];
        argv.extend_from_slice(extra);
        let cli = crate::cli::Cli::try_parse_from(argv).unwrap();
        let crate::cli::Command::HkBridge(a) = cli.command else {
            unreachable!()
        };
        plan(&a)
    }

    fn err(extra: &[&str]) -> String {
        format!("{:#}", args(extra).unwrap_err())
    }

    #[test]
    fn the_defaults_are_the_references() {
        let p = args(&[]).unwrap();
        assert_eq!(p.listen.to_string(), "127.0.0.1:7799");
        assert_eq!(p.token, None);
        assert_eq!(p.fps, 9.0);
        assert_eq!(p.keys.len(), 8);
        assert_eq!(p.watchdog, Duration::from_secs(3));
        assert_eq!(p.reset.len(), 8);
    }

    #[test]
    fn another_address_needs_a_token() {
        assert!(err(&["--listen", "0.0.0.0:7799"]).contains("needs a shared token"));
        let p = args(&["--listen", "0.0.0.0:7799", "--token", "t"]).unwrap();
        assert_eq!(p.token.as_deref(), Some("t"));
        // Another loopback port is still only reachable from this machine.
        assert!(args(&["--listen", "127.0.0.1:0"]).is_ok());
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("token");
        std::fs::write(&f, " \n").unwrap();
        let f = f.to_str().unwrap();
        assert!(err(&["--listen", "0.0.0.0:1", "--token-file", f]).contains("is empty"));
    }

    #[test]
    fn bad_flags_are_clear_errors() {
        assert!(err(&["--listen", "nowhere"]).contains("not an address"));
        assert!(err(&["--fps", "0"]).contains("--fps 0"));
        assert!(err(&["--watchdog=-1"]).contains("--watchdog"));
        assert!(err(&["--size", "12"]).contains("WIDTHxHEIGHT"));
        assert!(err(&["--crop", "1,2"]).contains("--crop"));
        assert!(err(&["--keys", "w,w"]).contains("twice"));
        assert!(err(&["--reset-script", "tap:nope"]).contains("--reset-script"));
        assert!(err(&["--token-file", "/nonexistent/token"]).contains("cannot read"));
        assert_eq!(
            args(&["--size", "1275x711"]).unwrap().size,
            Some((1275, 711))
        );
    }
}
