//! Held keys: which keys the bridge holds down, and the presses and releases a step's bitmask
//! needs. [`KeyDiff`] is the pure state machine (no device); [`HeldKeys`] drives a
//! [`Keyboard`] with it. A key is pressed only when it goes from up to down and released only
//! when it goes from down to up, as the reference does: a game reads a key held over several
//! steps as one long press, never as a stream of taps.

use std::fmt;

/// A key the bridge can press: one character (`w`, `j`, `1`) or a named key.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum KeyName {
    Char(char),
    Named(NamedKey),
}

/// Keys without a character of their own.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum NamedKey {
    Up,
    Down,
    Left,
    Right,
    Space,
    Enter,
    Escape,
    Tab,
    Shift,
    Control,
    Alt,
}

const NAMED: [(&str, NamedKey); 13] = [
    ("up", NamedKey::Up),
    ("down", NamedKey::Down),
    ("left", NamedKey::Left),
    ("right", NamedKey::Right),
    ("space", NamedKey::Space),
    ("enter", NamedKey::Enter),
    ("return", NamedKey::Enter),
    ("escape", NamedKey::Escape),
    ("esc", NamedKey::Escape),
    ("tab", NamedKey::Tab),
    ("shift", NamedKey::Shift),
    ("ctrl", NamedKey::Control),
    ("alt", NamedKey::Alt),
];

impl KeyName {
    /// Parses `w`, `J` (the same key as `j`), `space`, `up`, ...
    pub fn parse(text: &str) -> Result<Self, String> {
        let t = text.trim().to_lowercase();
        let mut chars = t.chars();
        if let (Some(c), None) = (chars.next(), chars.next())
            && c.is_ascii_alphanumeric()
        {
            return Ok(KeyName::Char(c));
        }
        NAMED
            .iter()
            .find(|(name, _)| *name == t)
            .map(|(_, k)| KeyName::Named(*k))
            .ok_or_else(|| {
                format!(
                    "unknown key `{text}`: a letter or digit, or one of {}",
                    NAMED.map(|(n, _)| n).join(", ")
                )
            })
    }
}

impl fmt::Display for KeyName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            KeyName::Char(c) => write!(f, "{c}"),
            KeyName::Named(k) => {
                let name = NAMED.iter().find(|(_, n)| n == k).map_or("?", |(s, _)| s);
                f.write_str(name)
            }
        }
    }
}

/// Parses a key map, `w,a,s,d,j,k,l,i`: the key for bit 0 first. Empty, over `max` keys, or a
/// key named twice is an error.
pub fn parse_key_map(text: &str, max: usize) -> Result<Vec<KeyName>, String> {
    let keys: Vec<KeyName> = text
        .split(',')
        .map(KeyName::parse)
        .collect::<Result<_, _>>()?;
    if keys.len() > max {
        return Err(format!("{} keys, at most {max}", keys.len()));
    }
    for (i, k) in keys.iter().enumerate() {
        if keys[..i].contains(k) {
            return Err(format!("key `{k}` is named twice"));
        }
    }
    Ok(keys)
}

/// One change to send to the keyboard: key `index` of the map goes down or up.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KeyChange {
    Press(usize),
    Release(usize),
}

/// The held-key state of `n` keys, as a bitmask, and the changes each new mask needs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct KeyDiff {
    n: usize,
    held: u32,
}

impl KeyDiff {
    /// `n` keys, all up. At most 32 (a step's mask is a `u32`).
    pub fn new(n: usize) -> Self {
        assert!(n <= 32, "at most 32 keys");
        Self { n, held: 0 }
    }

    pub fn held(&self) -> u32 {
        self.held
    }

    /// The changes that take the keys to `mask`: releases first, then presses, each in bit
    /// order (releasing first means a key swap never has both down at once). A bit at or above
    /// `n` is an error and changes nothing.
    pub fn to(&mut self, mask: u32) -> Result<Vec<KeyChange>, u32> {
        let valid = if self.n == 32 {
            u32::MAX
        } else {
            (1u32 << self.n) - 1
        };
        if mask & !valid != 0 {
            return Err(mask & !valid);
        }
        let up = self.held & !mask;
        let down = mask & !self.held;
        let mut out = Vec::with_capacity((up | down).count_ones() as usize);
        out.extend(
            (0..self.n)
                .filter(|i| up >> i & 1 == 1)
                .map(KeyChange::Release),
        );
        out.extend(
            (0..self.n)
                .filter(|i| down >> i & 1 == 1)
                .map(KeyChange::Press),
        );
        self.held = mask;
        Ok(out)
    }

    /// Releases every held key (reset, terminal, disconnect, watchdog, stop).
    pub fn release_all(&mut self) -> Vec<KeyChange> {
        self.to(0).expect("0 is a valid mask")
    }
}

/// Something that presses and releases keys: the OS (enigo) in the bridge.
pub trait Keyboard {
    fn press(&mut self, key: KeyName) -> Result<(), String>;
    fn release(&mut self, key: KeyName) -> Result<(), String>;
}

/// The key map, its held state and the keyboard that makes it real.
pub struct HeldKeys<K: Keyboard> {
    map: Vec<KeyName>,
    diff: KeyDiff,
    keyboard: K,
}

impl<K: Keyboard> HeldKeys<K> {
    pub fn new(map: Vec<KeyName>, keyboard: K) -> Self {
        let diff = KeyDiff::new(map.len());
        Self {
            map,
            diff,
            keyboard,
        }
    }

    pub fn map(&self) -> &[KeyName] {
        &self.map
    }

    pub fn held(&self) -> u32 {
        self.diff.held()
    }

    /// Holds exactly the keys of `mask`. A bit outside the map is an error naming the bits;
    /// a key the OS would not take is an error naming the key (the state then counts it as
    /// sent, so a later release still goes out).
    pub fn set(&mut self, mask: u32) -> Result<(), String> {
        let changes = self.diff.to(mask).map_err(|extra| {
            format!(
                "key mask {mask:#x} sets bits {extra:#x}, but the key map has {} keys",
                self.map.len()
            )
        })?;
        self.apply(&changes)
    }

    /// Releases every held key; returns how many were held.
    pub fn release_all(&mut self) -> Result<usize, String> {
        let changes = self.diff.release_all();
        self.apply(&changes)?;
        Ok(changes.len())
    }

    /// Presses `key` and releases it `hold` later (a reset's menu keys), outside the map's
    /// state.
    pub fn tap(&mut self, key: KeyName, hold: std::time::Duration) -> Result<(), String> {
        self.keyboard.press(key)?;
        std::thread::sleep(hold);
        self.keyboard.release(key)
    }

    fn apply(&mut self, changes: &[KeyChange]) -> Result<(), String> {
        let mut first_err = None;
        for c in changes {
            // Every change is attempted even after a failure, so one bad key cannot leave the
            // others held.
            let r = match *c {
                KeyChange::Press(i) => self.keyboard.press(self.map[i]),
                KeyChange::Release(i) => self.keyboard.release(self.map[i]),
            };
            if let Err(e) = r {
                first_err.get_or_insert(e);
            }
        }
        first_err.map_or(Ok(()), Err)
    }
}

impl<K: Keyboard> Drop for HeldKeys<K> {
    fn drop(&mut self) {
        let _ = self.release_all();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use KeyChange::{Press, Release};

    #[test]
    fn only_changed_keys_are_pressed_or_released() {
        let mut d = KeyDiff::new(8);
        assert_eq!(d.to(0).unwrap(), []);
        assert_eq!(d.to(0b101).unwrap(), [Press(0), Press(2)]);
        // Held keys stay held: nothing is sent again.
        assert_eq!(d.to(0b101).unwrap(), []);
        assert_eq!(d.to(0b110).unwrap(), [Release(0), Press(1)]);
        assert_eq!(d.to(0b1000_0110).unwrap(), [Press(7)]);
        assert_eq!(d.to(0).unwrap(), [Release(1), Release(2), Release(7)]);
        assert_eq!(d.held(), 0);
    }

    #[test]
    fn release_all_releases_exactly_the_held_keys() {
        let mut d = KeyDiff::new(8);
        d.to(0b1001_0001).unwrap();
        assert_eq!(d.release_all(), [Release(0), Release(4), Release(7)]);
        assert_eq!(d.release_all(), []);
        // After a release-all, the next step presses what it holds again.
        assert_eq!(d.to(0b1).unwrap(), [Press(0)]);
    }

    #[test]
    fn bits_outside_the_map_are_refused_and_change_nothing() {
        let mut d = KeyDiff::new(8);
        d.to(0b11).unwrap();
        assert_eq!(d.to(1 << 8 | 1), Err(1 << 8));
        assert_eq!(d.held(), 0b11);
        let mut all = KeyDiff::new(32);
        assert_eq!(all.to(u32::MAX).unwrap().len(), 32);
    }

    #[test]
    fn every_sequence_of_masks_sends_a_consistent_stream() {
        // Replaying the changes on a plain set gives the mask after every step, and no key is
        // pressed while down or released while up.
        let masks = [0u32, 3, 3, 255, 0, 17, 16, 255, 254, 1, 0, 0, 128];
        let mut d = KeyDiff::new(8);
        let mut down = 0u32;
        for m in masks {
            for c in d.to(m).unwrap() {
                match c {
                    Press(i) => {
                        assert_eq!(down >> i & 1, 0, "key {i} pressed while down");
                        down |= 1 << i;
                    }
                    Release(i) => {
                        assert_eq!(down >> i & 1, 1, "key {i} released while up");
                        down &= !(1 << i);
                    }
                }
            }
            assert_eq!(down, m);
        }
    }

    #[derive(Default)]
    struct Recorder {
        log: Vec<String>,
        refuse: Option<KeyName>,
    }

    impl Keyboard for &mut Recorder {
        fn press(&mut self, key: KeyName) -> Result<(), String> {
            self.log.push(format!("+{key}"));
            if self.refuse == Some(key) {
                return Err(format!("cannot press {key}"));
            }
            Ok(())
        }
        fn release(&mut self, key: KeyName) -> Result<(), String> {
            self.log.push(format!("-{key}"));
            Ok(())
        }
    }

    #[test]
    fn held_keys_drive_the_keyboard_and_release_on_drop() {
        let mut rec = Recorder {
            refuse: Some(KeyName::Char('s')),
            ..Recorder::default()
        };
        {
            let map = parse_key_map("w,a,s,d", 32).unwrap();
            let mut keys = HeldKeys::new(map, &mut rec);
            keys.set(0b0011).unwrap();
            keys.set(0b0011).unwrap();
            // A refused key is an error, but the other changes of the step still go out.
            let e = keys.set(0b1110).unwrap_err();
            assert!(e.contains("cannot press s"), "{e}");
            assert!(keys.set(0b1_0000).unwrap_err().contains("4 keys"));
            assert_eq!(keys.held(), 0b1110);
        }
        assert_eq!(rec.log, ["+w", "+a", "-w", "+s", "+d", "-a", "-s", "-d"]);
    }

    #[test]
    fn key_maps_parse_with_clear_errors() {
        assert_eq!(
            parse_key_map("w, A ,space,Up", 32).unwrap(),
            [
                KeyName::Char('w'),
                KeyName::Char('a'),
                KeyName::Named(NamedKey::Space),
                KeyName::Named(NamedKey::Up)
            ]
        );
        assert!(parse_key_map("w,w", 32).unwrap_err().contains("twice"));
        assert!(
            parse_key_map("w,", 32)
                .unwrap_err()
                .contains("unknown key ``")
        );
        assert!(parse_key_map("w,pgup", 32).unwrap_err().contains("one of"));
        assert!(parse_key_map("a,b,c", 2).unwrap_err().contains("at most 2"));
        assert_eq!(KeyName::parse("esc").unwrap().to_string(), "escape");
    }
}
