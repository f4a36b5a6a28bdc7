//! The game side of Hollow Knight training, `octorm hk-bridge`: it runs on the game machine,
//! listens for the trainer ([`crate::env::hollow_knight::HollowKnightEnv`]) over TCP, captures
//! the game window, presses and releases keys, and tails the event mod's log. The protocol is
//! [`crate::env::hollow_knight::protocol`] (`docs/hollow-knight-protocol.md`).
//!
//! - [`keys`]: the key map and the held-key state machine (presses and releases only on
//!   change; every key released on reset, fight end, disconnect, watchdog and stop);
//! - [`feed`]: the mod's log, followed and parsed, with the scene, health and fight end;
//! - [`capture`]: the [`capture::Capture`] interface, cropping and fitting frames, and the
//!   window capture (`xcap`);
//! - [`input`]: OS key events (`enigo`);
//! - [`script`]: the reset script that walks the knight into a fight;
//! - [`server`]: the loop that serves one trainer at a time;
//! - [`session`]: the validated options, and opening everything they name before serving.
//!
//! The OS parts (`capture::WindowCapture`, `input`, `session::open`) need the `bridge` cargo
//! feature; the rest builds, and is unit-tested, without it.

pub mod capture;
pub mod feed;
#[cfg(feature = "bridge")]
pub mod input;
pub mod keys;
pub mod script;
pub mod server;
pub mod session;
