//! The event mod's log as the bridge reads it: [`EventFeed`] follows the log with
//! [`LogTail`] (partial lines wait for their newline; a log rewritten when the game starts is
//! read again from its beginning), parses each line with [`parse_line`], and keeps what the
//! bridge needs to know between steps: the current scene, the player's health, whether the
//! fight has ended, and the events not yet sent.

use crate::env::hollow_knight::events::{Event, LogTail, parse_line};
use std::path::{Path, PathBuf};

/// What the log says about the game, and the events not yet handed out.
#[derive(Debug)]
pub struct EventFeed {
    tail: LogTail,
    hub: String,
    pending: Vec<Event>,
    scene: Option<String>,
    hp: i64,
    /// The scene went back to the hub since [`start_fight`](Self::start_fight).
    fight_over: bool,
    /// Lines that did not parse, for the bridge's log (each is also skipped).
    skipped: u64,
}

impl EventFeed {
    /// Follows the log at `path` from its current end (what is there was logged before the
    /// bridge started). A log that does not exist yet is followed from its first line once
    /// the game creates it.
    pub fn new(path: impl Into<PathBuf>, hub: &str) -> std::io::Result<Self> {
        Ok(Self {
            tail: LogTail::from_end(path)?,
            hub: hub.to_string(),
            pending: Vec::new(),
            scene: None,
            hp: 0,
            fight_over: false,
            skipped: 0,
        })
    }

    pub fn path(&self) -> &Path {
        self.tail.path()
    }

    /// Reads what the mod logged since the last poll; returns how many events it added.
    pub fn poll(&mut self) -> std::io::Result<usize> {
        let read = self.tail.poll()?;
        if read.restarted {
            tracing::info!(
                "the event log {} was rewritten (the game restarted?); reading it from its start",
                self.tail.path().display()
            );
        }
        let before = self.pending.len();
        for line in &read.lines {
            match parse_line(line) {
                Ok(l) => self.apply(l.event),
                Err(e) => {
                    self.skipped += 1;
                    tracing::warn!("skipping a log line the bridge cannot read: {e}");
                }
            }
        }
        Ok(self.pending.len() - before)
    }

    fn apply(&mut self, event: Event) {
        match &event {
            Event::SceneChanged { scene } => {
                if *scene == self.hub {
                    self.fight_over = true;
                }
                self.scene = Some(scene.clone());
            }
            Event::DamageTaken { hp, .. } | Event::Heal { hp, .. } => self.hp = *hp,
            _ => {}
        }
        self.pending.push(event);
    }

    /// A fight starts now with `hp` masks: events so far are dropped, the end flag cleared.
    pub fn start_fight(&mut self, hp: i64) {
        self.pending.clear();
        self.hp = hp;
        self.fight_over = false;
    }

    /// The events since the last call, in log order.
    pub fn take_events(&mut self) -> Vec<Event> {
        std::mem::take(&mut self.pending)
    }

    /// The events not yet taken.
    pub fn pending(&self) -> &[Event] {
        &self.pending
    }

    /// The last scene the log named (`None` before the first scene change).
    pub fn scene(&self) -> Option<&str> {
        self.scene.as_deref()
    }

    /// In the hub, or no scene seen yet (the bridge may start with the knight in the hub).
    pub fn in_hub(&self) -> bool {
        self.scene.as_deref().is_none_or(|s| s == self.hub)
    }

    /// The player's masks: the fight's starting health, then each hit and heal.
    pub fn hp(&self) -> i64 {
        self.hp
    }

    /// The scene went back to the hub since the fight started.
    pub fn fight_over(&self) -> bool {
        self.fight_over
    }

    /// Lines skipped because they did not parse.
    pub fn skipped(&self) -> u64 {
        self.skipped
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    fn append(path: &Path, bytes: &[u8]) {
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .unwrap();
        f.write_all(bytes).unwrap();
    }

    fn setup(initial: &[u8]) -> (tempfile::TempDir, PathBuf, EventFeed) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("custom_log.log");
        if !initial.is_empty() {
            append(&path, initial);
        }
        let feed = EventFeed::new(&path, "GG_Workshop").unwrap();
        (dir, path, feed)
    }

    #[test]
    fn lines_before_the_start_are_skipped_and_partial_lines_wait() {
        let (_dir, path, mut feed) = setup(b"1: <SceneChanged>|<GG_Workshop>\n2: <Hea");
        assert_eq!(feed.poll().unwrap(), 0);
        // The rest of the line that was unfinished at the start completes it.
        append(&path, b"l>|<9>|<1>\r\n3: <EnemyHealthChange>|<Mawlek Bo");
        assert_eq!(feed.poll().unwrap(), 1);
        assert_eq!(feed.hp(), 9);
        append(&path, b"dy>|<718>|<-32>\n");
        assert_eq!(feed.poll().unwrap(), 1);
        assert_eq!(
            feed.take_events(),
            [
                Event::Heal { hp: 9, amount: 1 },
                Event::EnemyHealthChange {
                    name: "Mawlek Body".into(),
                    hp: 718,
                    delta: -32
                }
            ]
        );
        assert!(feed.take_events().is_empty());
    }

    #[test]
    fn scene_health_and_the_fights_end_follow_the_events() {
        let (_dir, path, mut feed) = setup(b"");
        assert!(feed.in_hub(), "no scene yet counts as the hub");
        append(&path, b"0: <SceneChanged>|<GG_Mawlek>\n");
        feed.poll().unwrap();
        assert!(!feed.in_hub());
        feed.start_fight(9);
        assert!(
            feed.pending().is_empty(),
            "events before the fight are dropped"
        );
        append(
            &path,
            b"1: <DamageTaken>|<7>|<-2>\n2: <Heal>|<8>|<1>\n3: <SceneChanged>|<GG_Workshop>\n",
        );
        assert_eq!(feed.poll().unwrap(), 3);
        assert_eq!(feed.hp(), 8);
        assert!(feed.fight_over());
        assert!(feed.in_hub());
        feed.start_fight(9);
        assert!(!feed.fight_over());
        assert_eq!(feed.hp(), 9);
    }

    #[test]
    fn unknown_tags_are_forwarded_and_malformed_lines_skipped() {
        let (_dir, path, mut feed) = setup(b"");
        append(
            &path,
            b"0: HKRL Env Mod loaded\n1: <BossPhase>|<2>\n2: <DamageTaken>|<x>|<-1>\n3: <Heal>|<9>|<1>\n",
        );
        assert_eq!(feed.poll().unwrap(), 3);
        assert_eq!(feed.skipped(), 1);
        let events = feed.take_events();
        assert!(matches!(&events[0], Event::Unknown { tag, .. } if tag.is_empty()));
        assert!(matches!(&events[1], Event::Unknown { tag, .. } if tag == "BossPhase"));
        assert_eq!(events[2], Event::Heal { hp: 9, amount: 1 });
    }

    #[test]
    fn a_log_rewritten_at_game_start_is_read_from_its_beginning() {
        let (dir, path, mut feed) = setup(b"1: <SceneChanged>|<GG_Workshop>\n");
        append(&path, b"2: <SceneChanged>|<GG_Mawlek>\n");
        feed.poll().unwrap();
        assert_eq!(feed.scene(), Some("GG_Mawlek"));
        // The game restarts: the mod moves the old log aside and writes a new one, its first
        // line unfinished when the bridge looks.
        std::fs::rename(&path, dir.path().join("old.log")).unwrap();
        feed.poll().unwrap();
        append(&path, b"0: <SceneChanged>|<GG_Work");
        assert_eq!(feed.poll().unwrap(), 0);
        append(&path, b"shop>\n");
        assert_eq!(feed.poll().unwrap(), 1);
        assert_eq!(feed.scene(), Some("GG_Workshop"));
        // Rewritten in place, shorter than before.
        std::fs::write(&path, b"0: <Heal>|<5>|<1>\n").unwrap();
        assert_eq!(feed.poll().unwrap(), 1);
        assert_eq!(feed.hp(), 5);
    }
}
