//! The event mod's log: one line per fight event, parsed into [`Event`]s, and [`LogTail`],
//! which follows the log file as the game appends to it.
//!
//! The OC-STORM reference's mod (`HKRLEnv.dll`) writes `custom_log.log` in the game's
//! LocalLow save folder, one line per event, `<id>: <message>` with a counter `id`. The
//! messages it writes (docs/method.md section 7):
//!
//! | line                                      | [`Event`]                          |
//! |-------------------------------------------|------------------------------------|
//! | `<SceneChanged>\|<scene>`                 | [`Event::SceneChanged`]            |
//! | `<EnableEnemy>\|<name>\|<hp>`             | [`Event::EnableEnemy`]             |
//! | `<EnemyHealthChange>\|<name>\|<hp>\|<delta>` | [`Event::EnemyHealthChange`]    |
//! | `<DamageTaken>\|<hp>\|<damage>`           | [`Event::DamageTaken`]             |
//! | `<Heal>\|<hp>\|<amount>`                  | [`Event::Heal`]                    |
//! | anything else                             | [`Event::Unknown`]                 |
//!
//! Fields are separated by `|`; each field may be wrapped in `<...>` (the mod wraps all of
//! them) and surrounding whitespace and the line's `\r` are ignored. The `id:` prefix is
//! optional, and `id:<Tag>` and `id: <Tag>` both parse. The mod also logs lines without a tag
//! (`HKRL Env Mod loaded`): they are [`Event::Unknown`] with an empty tag. A known tag whose
//! fields do not parse (a missing field, a number that is not one) is a [`LogLineError`]: a
//! value, never a panic; the reader decides whether to skip or report it.
//!
//! At start the mod moves the previous log aside and writes a new `custom_log.log`, so the
//! file a tail follows can be replaced at any moment; [`LogTail`] notices (the file shrank, or
//! its first bytes changed) and starts again from the new file's beginning.

use serde::{Deserialize, Serialize};
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

/// One fight event from the mod's log (and in the protocol's observations).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Event {
    /// The game loaded `scene`. Back in the boss hub (`GG_Workshop`) means the fight is over.
    SceneChanged { scene: String },
    /// An enemy `name` appeared with `hp` health.
    EnableEnemy { name: String, hp: i64 },
    /// Enemy `name` now has `hp` health, after a change of `delta` (negative: it was hit).
    EnemyHealthChange { name: String, hp: i64, delta: i64 },
    /// The player was hit: `hp` masks left after `damage` (the mod logs it negative).
    DamageTaken { hp: i64, damage: i64 },
    /// The player healed `amount` masks, to `hp`.
    Heal { hp: i64, amount: i64 },
    /// A line this parser does not know: an unknown tag, or no tag at all (`tag` is empty and
    /// `fields` holds the text). Forwarded, never an error, so a newer mod does not break an
    /// older trainer.
    Unknown { tag: String, fields: Vec<String> },
}

/// A parsed log line: the mod's counter (when the line has one) and the event.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LogLine {
    pub id: Option<u64>,
    pub event: Event,
}

/// A line with a known tag whose fields do not parse.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LogLineError {
    #[error("`{tag}` needs {expected} fields after the tag, got {got} in `{line}`")]
    MissingFields {
        tag: &'static str,
        expected: usize,
        got: usize,
        line: String,
    },
    #[error("`{tag}` field {index} is not an integer: `{value}` in `{line}`")]
    NotAnInteger {
        tag: &'static str,
        index: usize,
        value: String,
        line: String,
    },
    #[error("empty log line")]
    Empty,
}

/// `<value>` → `value`; whitespace and any `<`/`>` around it removed (as the reference does).
fn clean(field: &str) -> &str {
    field.trim().trim_matches(|c| c == '<' || c == '>').trim()
}

/// Parses one log line (with or without its line ending).
pub fn parse_line(line: &str) -> Result<LogLine, LogLineError> {
    let raw = line.trim_end_matches(['\r', '\n']);
    let text = raw.trim();
    if text.is_empty() {
        return Err(LogLineError::Empty);
    }
    // `17: <Tag>|...`: the counter is the digits before the first ':'.
    let (id, message) = match text.split_once(':') {
        Some((head, rest))
            if !head.trim().is_empty() && head.trim().bytes().all(|b| b.is_ascii_digit()) =>
        {
            (head.trim().parse::<u64>().ok(), rest.trim())
        }
        _ => (None, text),
    };
    let event = parse_message(message, raw)?;
    Ok(LogLine { id, event })
}

/// Parses the part after the counter: `<Tag>|<field>|...`.
pub fn parse_message(message: &str, line: &str) -> Result<Event, LogLineError> {
    let message = message.trim();
    if !message.starts_with('<') {
        return Ok(Event::Unknown {
            tag: String::new(),
            fields: vec![message.to_string()],
        });
    }
    let mut parts = message.split('|');
    let tag = clean(parts.next().unwrap_or_default());
    let fields: Vec<&str> = parts.map(clean).collect();
    let need = |name: &'static str, n: usize| -> Result<(), LogLineError> {
        if fields.len() < n {
            Err(LogLineError::MissingFields {
                tag: name,
                expected: n,
                got: fields.len(),
                line: line.to_string(),
            })
        } else {
            Ok(())
        }
    };
    let int = |name: &'static str, index: usize| -> Result<i64, LogLineError> {
        fields[index]
            .parse::<i64>()
            .map_err(|_| LogLineError::NotAnInteger {
                tag: name,
                index: index + 1,
                value: fields[index].to_string(),
                line: line.to_string(),
            })
    };
    Ok(match tag {
        "SceneChanged" => {
            need("SceneChanged", 1)?;
            Event::SceneChanged {
                scene: fields[0].to_string(),
            }
        }
        "EnableEnemy" => {
            need("EnableEnemy", 2)?;
            Event::EnableEnemy {
                name: fields[0].to_string(),
                hp: int("EnableEnemy", 1)?,
            }
        }
        "EnemyHealthChange" => {
            need("EnemyHealthChange", 3)?;
            Event::EnemyHealthChange {
                name: fields[0].to_string(),
                hp: int("EnemyHealthChange", 1)?,
                delta: int("EnemyHealthChange", 2)?,
            }
        }
        "DamageTaken" => {
            need("DamageTaken", 2)?;
            Event::DamageTaken {
                hp: int("DamageTaken", 0)?,
                damage: int("DamageTaken", 1)?,
            }
        }
        "Heal" => {
            need("Heal", 2)?;
            Event::Heal {
                hp: int("Heal", 0)?,
                amount: int("Heal", 1)?,
            }
        }
        other => Event::Unknown {
            tag: other.to_string(),
            fields: fields.iter().map(|f| f.to_string()).collect(),
        },
    })
}

/// What one [`LogTail::poll`] found.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct TailRead {
    /// Complete lines appended since the last poll, without their line endings.
    pub lines: Vec<String>,
    /// The file was replaced or truncated since the last poll (or vanished), so reading
    /// started again from its beginning and an unfinished line from the old file was dropped.
    pub restarted: bool,
}

/// Bytes of the file's beginning remembered to notice a rewrite that grew past the old size
/// between two polls.
const FINGERPRINT: usize = 64;
/// An unfinished line longer than this is dropped (a log without newlines must not grow
/// memory without bound).
const MAX_PENDING: usize = 1 << 20;

/// Follows a log file that another process appends to: each [`poll`](Self::poll) returns the
/// complete lines added since the last one. An unfinished last line is kept until its newline
/// arrives. The file is opened afresh each poll, so a file moved aside and recreated is seen.
#[derive(Debug)]
pub struct LogTail {
    path: PathBuf,
    /// Bytes of the file consumed so far (complete lines and `pending`).
    offset: u64,
    /// The unfinished last line.
    pending: Vec<u8>,
    /// The file's first bytes as last seen (up to [`FINGERPRINT`]).
    head: Vec<u8>,
}

impl LogTail {
    /// Follows `path` from its beginning: the first poll returns every line already there.
    pub fn new(path: impl Into<PathBuf>) -> Self {
        Self {
            path: path.into(),
            offset: 0,
            pending: Vec::new(),
            head: Vec::new(),
        }
    }

    /// Follows `path` from its current end: lines already there are skipped (a missing file
    /// counts as empty). A partial last line is kept, so its rest completes it.
    pub fn from_end(path: impl Into<PathBuf>) -> std::io::Result<Self> {
        let mut tail = Self::new(path);
        tail.poll()?;
        Ok(tail)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Bytes consumed so far.
    pub fn offset(&self) -> u64 {
        self.offset
    }

    fn restart(&mut self) {
        self.offset = 0;
        self.pending.clear();
        self.head.clear();
    }

    /// Reads what was appended since the last poll.
    pub fn poll(&mut self) -> std::io::Result<TailRead> {
        let mut read = TailRead::default();
        let mut file = match std::fs::File::open(&self.path) {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                // Moved aside, not yet recreated: whatever comes next is a new file.
                read.restarted = self.offset > 0;
                self.restart();
                return Ok(read);
            }
            Err(e) => return Err(e),
        };
        let len = file.metadata()?.len();
        let mut head = Vec::with_capacity(FINGERPRINT);
        (&mut file)
            .take(FINGERPRINT as u64)
            .read_to_end(&mut head)?;
        // Shorter than what was read, or a different beginning: a new file.
        if len < self.offset || !head.starts_with(&self.head) {
            read.restarted = true;
            self.restart();
        }
        self.head = head;
        file.seek(SeekFrom::Start(self.offset))?;
        let mut new = Vec::new();
        // Read only up to the size seen above: bytes appended meanwhile wait for the next
        // poll, so `offset` always matches what was consumed.
        (&mut file).take(len - self.offset).read_to_end(&mut new)?;
        self.offset += new.len() as u64;
        self.pending.extend_from_slice(&new);
        if let Some(last_nl) = self.pending.iter().rposition(|&b| b == b'\n') {
            let rest = self.pending.split_off(last_nl + 1);
            let complete = std::mem::replace(&mut self.pending, rest);
            for line in complete.split(|&b| b == b'\n') {
                let line = String::from_utf8_lossy(line);
                let line = line.trim_end_matches('\r');
                if !line.is_empty() {
                    read.lines.push(line.to_string());
                }
            }
        }
        if self.pending.len() > MAX_PENDING {
            self.pending.clear();
        }
        Ok(read)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    fn event(line: &str) -> Event {
        parse_line(line).unwrap().event
    }

    #[test]
    fn parses_every_event_kind() {
        assert_eq!(
            parse_line("12: <SceneChanged>|<GG_Mawlek>\r\n").unwrap(),
            LogLine {
                id: Some(12),
                event: Event::SceneChanged {
                    scene: "GG_Mawlek".into()
                }
            }
        );
        assert_eq!(
            event("13: <EnableEnemy>|<Mawlek Body>|<750>"),
            Event::EnableEnemy {
                name: "Mawlek Body".into(),
                hp: 750
            }
        );
        assert_eq!(
            event("14: <EnemyHealthChange>|<Mawlek Body>|<718>|<-32>"),
            Event::EnemyHealthChange {
                name: "Mawlek Body".into(),
                hp: 718,
                delta: -32
            }
        );
        assert_eq!(
            event("15: <DamageTaken>|<7>|<-2>"),
            Event::DamageTaken { hp: 7, damage: -2 }
        );
        assert_eq!(
            event("16: <Heal>|<8>|<1>"),
            Event::Heal { hp: 8, amount: 1 }
        );
    }

    #[test]
    fn accepts_the_spellings_of_the_prefix_and_fields() {
        // `id:<Tag>` without a space, bare fields, no counter at all.
        assert_eq!(
            parse_line("7:<Heal>|3|1").unwrap(),
            LogLine {
                id: Some(7),
                event: Event::Heal { hp: 3, amount: 1 }
            }
        );
        assert_eq!(
            parse_line("<SceneChanged>|GG_Workshop").unwrap(),
            LogLine {
                id: None,
                event: Event::SceneChanged {
                    scene: "GG_Workshop".into()
                }
            }
        );
        // A scene name with a colon is not mistaken for a counter.
        assert_eq!(
            event("<SceneChanged>|<a:b>"),
            Event::SceneChanged {
                scene: "a:b".into()
            }
        );
    }

    #[test]
    fn unknown_tags_and_untagged_lines_are_typed_unknown() {
        assert_eq!(
            event("20: <BossPhase>|<2>|<x>"),
            Event::Unknown {
                tag: "BossPhase".into(),
                fields: vec!["2".into(), "x".into()]
            }
        );
        assert_eq!(
            event("0: HKRL Env Mod loaded"),
            Event::Unknown {
                tag: String::new(),
                fields: vec!["HKRL Env Mod loaded".into()]
            }
        );
        assert_eq!(
            event("<>"),
            Event::Unknown {
                tag: String::new(),
                fields: vec![]
            }
        );
    }

    #[test]
    fn malformed_known_tags_are_errors_not_panics() {
        assert!(matches!(
            parse_line("1: <EnemyHealthChange>|<Mawlek Body>|<718>"),
            Err(LogLineError::MissingFields {
                tag: "EnemyHealthChange",
                expected: 3,
                got: 2,
                ..
            })
        ));
        let e = parse_line("1: <DamageTaken>|<seven>|<-1>").unwrap_err();
        assert!(e.to_string().contains("`seven`"), "{e}");
        assert_eq!(parse_line("  \r\n"), Err(LogLineError::Empty));
        for junk in [
            "|||",
            "<Heal>",
            "<Heal>|",
            "9999999999999999999999: x",
            "::",
            "é|<",
        ] {
            let _ = parse_line(junk);
        }
    }

    #[test]
    fn events_round_trip_through_json() {
        let e = Event::EnemyHealthChange {
            name: "Lobster".into(),
            hp: 10,
            delta: -21,
        };
        let json = serde_json::to_string(&e).unwrap();
        assert_eq!(
            json,
            r#"{"kind":"enemy_health_change","name":"Lobster","hp":10,"delta":-21}"#
        );
        assert_eq!(serde_json::from_str::<Event>(&json).unwrap(), e);
    }

    fn append(path: &Path, bytes: &[u8]) {
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .unwrap();
        f.write_all(bytes).unwrap();
    }

    #[test]
    fn tail_returns_appended_lines_and_keeps_partial_ones() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("custom_log.log");
        let mut tail = LogTail::new(&path);
        assert_eq!(tail.poll().unwrap(), TailRead::default());
        append(
            &path,
            b"1: <SceneChanged>|<GG_Mawlek>\r\n2: <EnableEnemy>|<Maw",
        );
        assert_eq!(
            tail.poll().unwrap().lines,
            ["1: <SceneChanged>|<GG_Mawlek>"]
        );
        assert!(tail.poll().unwrap().lines.is_empty());
        append(&path, b"lek Body>|<750>");
        assert!(tail.poll().unwrap().lines.is_empty());
        append(&path, b"\r\n3: <Heal>|<9>|<1>\n");
        assert_eq!(
            tail.poll().unwrap().lines,
            ["2: <EnableEnemy>|<Mawlek Body>|<750>", "3: <Heal>|<9>|<1>"]
        );
        assert_eq!(tail.offset(), std::fs::metadata(&path).unwrap().len());
    }

    #[test]
    fn tail_from_end_skips_what_is_there() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("custom_log.log");
        append(&path, b"1: <SceneChanged>|<GG_Workshop>\n2: <Hea");
        let mut tail = LogTail::from_end(&path).unwrap();
        append(&path, b"l>|<9>|<1>\n");
        assert_eq!(tail.poll().unwrap().lines, ["2: <Heal>|<9>|<1>"]);
    }

    #[test]
    fn tail_restarts_on_a_truncated_or_rewritten_log() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("custom_log.log");
        append(
            &path,
            b"1: <SceneChanged>|<GG_Workshop>\n2: <Heal>|<9>|<1>\n3: <Dam",
        );
        let mut tail = LogTail::new(&path);
        assert_eq!(tail.poll().unwrap().lines.len(), 2);

        // The game restarts: the log is truncated and rewritten, shorter than before.
        std::fs::write(&path, b"0: HKRL Env Mod loaded\n").unwrap();
        let read = tail.poll().unwrap();
        assert!(read.restarted);
        assert_eq!(read.lines, ["0: HKRL Env Mod loaded"]);

        // Rewritten again and already longer than what was read: the first bytes differ.
        let mut long = b"0: HKRL Env Mod started again, a longer first line\n".to_vec();
        long.extend_from_slice(b"1: <SceneChanged>|<GG_Workshop>\n");
        std::fs::write(&path, &long).unwrap();
        let read = tail.poll().unwrap();
        assert!(read.restarted);
        assert_eq!(read.lines.len(), 2);

        // Moved aside: nothing to read, then the new file from its start.
        std::fs::rename(&path, dir.path().join("old_custom_log.log")).unwrap();
        assert!(tail.poll().unwrap().restarted);
        append(&path, b"0: <SceneChanged>|<GG_Workshop>\n");
        let read = tail.poll().unwrap();
        assert!(!read.restarted);
        assert_eq!(read.lines, ["0: <SceneChanged>|<GG_Workshop>"]);
    }
}
