//! `octorm hk-bridge`: the game side of Hollow Knight training. The arguments are validated
//! into [`Plan`] first (address, token, key map, scripts, sizes), so a bad flag is an error
//! before anything is opened; then the window is found, the keyboard opened, the log followed
//! and the listener bound, and [`crate::hk_bridge::server::Bridge`] serves until Ctrl-C (exit
//! code 130, every key released).

use crate::cli::HkBridgeArgs;
use crate::env::hollow_knight::protocol::{FrameEncoding, MAX_FRAME_SIDE, MAX_KEYS};
use crate::hk_bridge::capture::Crop;
use crate::hk_bridge::keys::{KeyName, parse_key_map};
use crate::hk_bridge::script::{ResetStep, parse_script};
use anyhow::{Context, bail};
use std::net::{SocketAddr, ToSocketAddrs};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

/// The validated arguments.
#[derive(Debug)]
pub struct Plan {
    pub listen: SocketAddr,
    pub token: Option<String>,
    pub window: String,
    pub log: PathBuf,
    pub fps: f64,
    pub crop: Crop,
    pub size: Option<(u32, u32)>,
    pub encoding: FrameEncoding,
    pub keys: Vec<KeyName>,
    pub boss: String,
    pub watchdog: Duration,
    pub max_hp: i64,
    pub hub: String,
    pub reset: Vec<ResetStep>,
    pub first_reset: Vec<ResetStep>,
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
    let plan = plan(&args)?;
    serve(plan)
}

#[cfg(not(feature = "bridge"))]
fn serve(_plan: Plan) -> anyhow::Result<ExitCode> {
    bail!(
        "this octorm was built without the `bridge` feature (window capture and key events); \
         build the game side with `cargo build --release --features bridge`"
    )
}

#[cfg(feature = "bridge")]
fn serve(plan: Plan) -> anyhow::Result<ExitCode> {
    use crate::env::hollow_knight::protocol::{self, GameConfig};
    use crate::hk_bridge::capture::{Capture, WindowCapture, fit};
    use crate::hk_bridge::feed::EventFeed;
    use crate::hk_bridge::input::SystemKeyboard;
    use crate::hk_bridge::keys::HeldKeys;
    use crate::hk_bridge::server::{Bridge, Settings};
    use std::io::Write;
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};

    let mut capture = WindowCapture::open(&plan.window, plan.crop)
        .map_err(anyhow::Error::msg)
        .context("cannot find the game window")?;
    let first = capture
        .grab()
        .map_err(anyhow::Error::msg)
        .context("cannot capture the game window")?;
    let (width, height) = plan
        .size
        .unwrap_or((first.width as u32, first.height as u32));
    if let Some(path) = &plan.snapshot {
        let frame = fit(first, width, height);
        let png = protocol::encode_png(&frame)?;
        std::fs::write(path, png).with_context(|| format!("cannot write {}", path.display()))?;
        println!(
            "{}: {width}x{height} from the {}",
            path.display(),
            capture.describe()
        );
        return Ok(ExitCode::SUCCESS);
    }
    let keyboard = SystemKeyboard::open().map_err(anyhow::Error::msg)?;
    let keys = HeldKeys::new(plan.keys.clone(), keyboard);
    if !plan.log.exists() {
        tracing::warn!(
            "the event log {} does not exist yet; it is read from its start once the game writes it",
            plan.log.display()
        );
    }
    let feed = EventFeed::new(&plan.log, &plan.hub)
        .with_context(|| format!("cannot read the event log {}", plan.log.display()))?;
    let game = GameConfig {
        fps: plan.fps,
        width,
        height,
        encoding: plan.encoding,
        keys: plan.keys.iter().map(|k| k.to_string()).collect(),
        boss: plan.boss.clone(),
    };
    let settings = Settings {
        game: game.clone(),
        token: plan.token.clone(),
        watchdog: plan.watchdog,
        max_hp: plan.max_hp,
        reset: plan.reset.clone(),
        first_reset: plan.first_reset.clone(),
    };
    let listener = std::net::TcpListener::bind(plan.listen)
        .with_context(|| format!("cannot listen on {}", plan.listen))?;
    let local = listener.local_addr()?;
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    ctrlc::set_handler(move || flag.store(true, Ordering::SeqCst))
        .context("cannot install the Ctrl-C handler")?;
    println!(
        "octorm hk-bridge: listening on {local} for the trainer; the {}, {width}x{height} {} frames at {} steps/s, keys {}, boss {}, log {}{}",
        capture.describe(),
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
    let mut bridge = Bridge::new(settings, capture, keys, feed, stop);
    bridge.serve(listener).context("the bridge stopped")?;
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
