//! OS key events through `enigo`: `SendInput` with the key's scan code on Windows (what a
//! Unity game reads), XTest on X11 (the tests, under Xvfb). The events go to the window that
//! has the keyboard focus, so the game window must be in front.

use super::keys::{KeyName, Keyboard, NamedKey};
use enigo::{Direction, Enigo, Key, Keyboard as _, Settings};

/// The system keyboard.
pub struct SystemKeyboard {
    enigo: Enigo,
}

impl SystemKeyboard {
    pub fn open() -> Result<Self, String> {
        let settings = Settings {
            // The bridge releases what it holds itself; enigo doing it again on drop is a
            // second guard for a panic.
            release_keys_when_dropped: true,
            ..Settings::default()
        };
        let enigo = Enigo::new(&settings)
            .map_err(|e| format!("cannot open the keyboard for key events: {e}"))?;
        Ok(Self { enigo })
    }

    fn send(&mut self, key: KeyName, dir: Direction) -> Result<(), String> {
        let k = match key {
            KeyName::Char(c) => Key::Unicode(c),
            KeyName::Named(n) => match n {
                NamedKey::Up => Key::UpArrow,
                NamedKey::Down => Key::DownArrow,
                NamedKey::Left => Key::LeftArrow,
                NamedKey::Right => Key::RightArrow,
                NamedKey::Space => Key::Space,
                NamedKey::Enter => Key::Return,
                NamedKey::Escape => Key::Escape,
                NamedKey::Tab => Key::Tab,
                NamedKey::Shift => Key::Shift,
                NamedKey::Control => Key::Control,
                NamedKey::Alt => Key::Alt,
            },
        };
        self.enigo.key(k, dir).map_err(|e| {
            let what = if dir == Direction::Press {
                "press"
            } else {
                "release"
            };
            format!("cannot {what} key `{key}`: {e}")
        })
    }
}

impl Keyboard for SystemKeyboard {
    fn press(&mut self, key: KeyName) -> Result<(), String> {
        self.send(key, Direction::Press)
    }

    fn release(&mut self, key: KeyName) -> Result<(), String> {
        self.send(key, Direction::Release)
    }
}
