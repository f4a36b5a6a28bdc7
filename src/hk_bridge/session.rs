//! One run of the bridge, from validated options to a served listener: [`Plan`] is what the
//! command checked its flags into, [`open`] finds the window, takes the first frame (and with
//! `snapshot` writes it and stops there), opens the keyboard and the event log, binds the
//! listener and installs the Ctrl-C handler; [`Ready::serve`] then runs
//! [`super::server::Bridge`] until Ctrl-C. What the user reads is printed by the command, from
//! what [`Opened`] and [`Ready`] carry.
//!
//! Only [`Plan`] builds without the `bridge` feature (the command validates flags either way).

use super::capture::Crop;
use super::keys::KeyName;
use super::script::ResetStep;
use crate::env::hollow_knight::protocol::FrameEncoding;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

#[cfg(feature = "bridge")]
pub use wiring::{Opened, Ready, open};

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

#[cfg(feature = "bridge")]
mod wiring {
    use super::Plan;
    use crate::env::hollow_knight::protocol::{self, GameConfig};
    use crate::hk_bridge::capture::{Capture, WindowCapture, fit};
    use crate::hk_bridge::feed::EventFeed;
    use crate::hk_bridge::input::SystemKeyboard;
    use crate::hk_bridge::keys::HeldKeys;
    use crate::hk_bridge::server::{Bridge, Settings};
    use anyhow::Context;
    use std::net::{SocketAddr, TcpListener};
    use std::path::PathBuf;
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};

    /// What [`open`] got to.
    pub enum Opened {
        /// `plan.snapshot` was set: the first frame, fitted to the frame size, is written
        /// there and nothing else was opened.
        Snapshot {
            path: PathBuf,
            width: u32,
            height: u32,
            /// The capture's [`Capture::describe`].
            source: String,
        },
        /// Boxed because the bridge it holds dwarfs the other variant.
        Ready(Box<Ready>),
    }

    /// Everything open and the listener bound, not yet accepting.
    pub struct Ready {
        /// The bound address (the port is the OS's choice where the plan's was 0).
        pub local: SocketAddr,
        /// The capture's [`Capture::describe`].
        pub source: String,
        /// What every Welcome announces, frame size included.
        pub game: GameConfig,
        bridge: Bridge<WindowCapture, SystemKeyboard>,
        listener: TcpListener,
    }

    impl Ready {
        /// Serves trainers until Ctrl-C; every key is released when it returns.
        pub fn serve(mut self) -> anyhow::Result<()> {
            self.bridge
                .serve(self.listener)
                .context("the bridge stopped")
        }
    }

    /// Opens what `plan` names, in the order that makes a missing window the first error and
    /// lets `--snapshot` run without a keyboard, a log or a free port.
    pub fn open(plan: &Plan) -> anyhow::Result<Opened> {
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
            std::fs::write(path, png)
                .with_context(|| format!("cannot write {}", path.display()))?;
            return Ok(Opened::Snapshot {
                path: path.clone(),
                width,
                height,
                source: capture.describe(),
            });
        }
        let ready = prepare(plan, capture, width, height)?;
        Ok(Opened::Ready(Box::new(ready)))
    }

    /// The rest of [`open`], once the frame size is known.
    fn prepare(
        plan: &Plan,
        capture: WindowCapture,
        width: u32,
        height: u32,
    ) -> anyhow::Result<Ready> {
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
        let listener = TcpListener::bind(plan.listen)
            .with_context(|| format!("cannot listen on {}", plan.listen))?;
        let local = listener.local_addr()?;
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        ctrlc::set_handler(move || flag.store(true, Ordering::SeqCst))
            .context("cannot install the Ctrl-C handler")?;
        let source = capture.describe();
        let bridge = Bridge::new(settings, capture, keys, feed, stop);
        Ok(Ready {
            local,
            source,
            game,
            bridge,
            listener,
        })
    }
}
