//! The Atari adapter: ALE 0.6 (through `ale-sys`, ROMs bundled by `ale`) under the protocol of
//! docs/method.md section 1.
//!
//! - no sticky actions by default (`repeat_action_probability = 0`; 0.25 gives "v5");
//! - 1..=`noop_max` random no-op raw frames after each reset, drawn from a seeded RNG;
//! - frame skip 4: rewards summed, the observation the pixel-wise max of the last two raw
//!   frames; if the game ends inside the skip the step stops there and the observation is the
//!   max of the last two frames grabbed (the final frame alone if it ended before the
//!   second-to-last raw frame of the skip);
//! - a life loss is flagged, not terminal; the time limit truncates, never terminates;
//! - the game's minimal action set unless `full_action_space`.
//!
//! The `ale` crate's wrapper has no setters and asserts on every `act`, so this module talks
//! to `ale-sys` directly and uses `ale` only for the bundled ROM bytes.

use super::frame::Frame;
use super::interface::{Action, ActionSpace, Env, EnvError, Observation, Step};
use crate::config::EnvSection;
use ale::BundledRom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::ffi::CString;
use std::path::PathBuf;
use std::sync::Once;

macro_rules! roms {
    ($($name:literal => $variant:ident),* $(,)?) => {
        fn bundled(name: &str) -> Option<BundledRom> {
            match name {
                $($name => Some(BundledRom::$variant),)*
                _ => None,
            }
        }
    };
}
super::games::atari_games!(roms);

/// ALE's action names, indexed by ALE action id.
const ACTION_NAMES: [&str; 18] = [
    "NOOP",
    "FIRE",
    "UP",
    "RIGHT",
    "LEFT",
    "DOWN",
    "UPRIGHT",
    "UPLEFT",
    "DOWNRIGHT",
    "DOWNLEFT",
    "UPFIRE",
    "RIGHTFIRE",
    "LEFTFIRE",
    "DOWNFIRE",
    "UPRIGHTFIRE",
    "UPLEFTFIRE",
    "DOWNRIGHTFIRE",
    "DOWNLEFTFIRE",
];

/// ALE's NOOP action id.
const NOOP: i32 = 0;

/// Writes the ROM where ALE can load it. ALE 0.6 reads ROMs from files only and recognises the
/// game by the file name, so the name must stay `<game>.bin`; the write goes through a temp
/// file and a rename so parallel processes never see half a ROM.
fn rom_file(game: &str, rom: &BundledRom) -> Result<PathBuf, EnvError> {
    let dir = std::env::temp_dir().join(format!("octorm-roms-{}", env!("CARGO_PKG_VERSION")));
    let path = dir.join(rom.filename());
    let data = rom.data();
    if std::fs::metadata(&path).is_ok_and(|m| m.len() == data.len() as u64) {
        return Ok(path);
    }
    let err = |source| EnvError::RomWrite {
        game: game.to_string(),
        path: path.clone(),
        source,
    };
    std::fs::create_dir_all(&dir).map_err(err)?;
    let tmp = dir.join(format!(".{}.{}", rom.filename(), std::process::id()));
    std::fs::write(&tmp, data).map_err(err)?;
    std::fs::rename(&tmp, &path).map_err(err)?;
    Ok(path)
}

/// An owned ALE instance.
struct Ale(*mut ale_sys::ALEInterface);

impl Drop for Ale {
    fn drop(&mut self) {
        // SAFETY: the pointer came from ALE_new and is deleted exactly once.
        unsafe { ale_sys::ALE_del(self.0) }
    }
}

/// An Atari game under the OC-STORM protocol.
pub struct AtariEnv {
    ale: Ale,
    game: String,
    rom_path: CString,
    config: EnvSection,
    /// ALE action id per agent action.
    actions: Vec<i32>,
    width: usize,
    height: usize,
    rng: ChaCha8Rng,
    /// Raw frames since the last reset, no-ops included: what the time limit counts.
    episode_frames: u64,
    lives: i32,
    /// Screens of the second-to-last and last raw frame of a step.
    screens: [Vec<u8>; 2],
    started: bool,
}

// SAFETY: the ALE instance is owned by this value alone and never shared, so moving it to
// another thread is sound; ALE keeps no thread-local state.
unsafe impl Send for AtariEnv {}

impl AtariEnv {
    pub fn new(config: &EnvSection) -> Result<Self, EnvError> {
        let rom =
            bundled(&config.game).ok_or_else(|| EnvError::UnknownGame(config.game.clone()))?;
        static QUIET: Once = Once::new();
        // SAFETY: sets a global log level; 2 = errors only (no banner on stderr per instance).
        QUIET.call_once(|| unsafe { ale_sys::setLoggerMode(2) });
        let path = rom_file(&config.game, &rom)?;
        let rom_path = CString::new(path.to_string_lossy().as_bytes()).expect("no NUL in path");
        // SAFETY: ALE_new returns a fresh instance or null.
        let ptr = unsafe { ale_sys::ALE_new() };
        assert!(!ptr.is_null(), "ALE_new returned null");
        let mut env = Self {
            ale: Ale(ptr),
            game: config.game.clone(),
            rom_path,
            config: config.clone(),
            actions: Vec::new(),
            width: 0,
            height: 0,
            rng: ChaCha8Rng::seed_from_u64(0),
            episode_frames: 0,
            lives: 0,
            screens: [Vec::new(), Vec::new()],
            started: false,
        };
        env.load(0);
        Ok(env)
    }

    /// (Re)loads the ROM with ALE's own RNG seeded; settings only take effect on load.
    fn load(&mut self, seed: u64) {
        let p = self.ale.0;
        let key = |s: &str| CString::new(s).expect("static key");
        // SAFETY: p is a live ALE instance; keys and the ROM path are NUL-terminated.
        unsafe {
            ale_sys::setFloat(
                p,
                key("repeat_action_probability").as_ptr(),
                self.config.repeat_action_probability as f32,
            );
            // ALE takes an int seed; fold the 64-bit seed so nearby seeds stay distinct. ALE
            // reads 0 as "seed from the clock" (which randomises the console's RAM at every
            // reset), so the fold never gives 0.
            let folded = 1 + ((seed ^ (seed >> 31)) % (i32::MAX as u64 - 1)) as i32;
            ale_sys::setInt(p, key("random_seed").as_ptr(), folded);
            ale_sys::setInt(p, key("frame_skip").as_ptr(), 1);
            ale_sys::loadROM(p, self.rom_path.as_ptr());
            let minimal = !self.config.full_action_space;
            let n = if minimal {
                ale_sys::getMinimalActionSize(p)
            } else {
                ale_sys::getLegalActionSize(p)
            };
            self.actions = vec![0; n.max(0) as usize];
            if minimal {
                ale_sys::getMinimalActionSet(p, self.actions.as_mut_ptr());
            } else {
                ale_sys::getLegalActionSet(p, self.actions.as_mut_ptr());
            }
            self.width = ale_sys::getScreenWidth(p) as usize;
            self.height = ale_sys::getScreenHeight(p) as usize;
        }
        let size = self.width * self.height * 3;
        self.screens = [vec![0; size], vec![0; size]];
    }

    fn grab(&mut self, slot: usize) {
        // SAFETY: the buffer holds width * height * 3 bytes, what getScreenRGB writes.
        unsafe { ale_sys::getScreenRGB(self.ale.0, self.screens[slot].as_mut_ptr()) }
    }

    fn frame_from(&self, slot: usize) -> Frame {
        Frame {
            width: self.width,
            height: self.height,
            data: self.screens[slot].clone(),
        }
    }

    /// The game's name (ALE ROM name).
    pub fn game(&self) -> &str {
        &self.game
    }

    /// Lives left, as ALE reports them.
    pub fn lives(&self) -> i32 {
        // SAFETY: live instance.
        unsafe { ale_sys::lives(self.ale.0) }
    }

    /// ALE's own count of raw frames since the ROM was loaded; independent of this adapter's
    /// bookkeeping, which makes it a check on the frame skip.
    pub fn ale_frame_number(&self) -> i64 {
        // SAFETY: live instance.
        i64::from(unsafe { ale_sys::getFrameNumber(self.ale.0) })
    }

    /// Runs one raw emulator frame with ALE action `ale_action` and returns its reward.
    /// Bypasses the protocol; for tests and tools that need raw frames.
    pub fn raw_act(&mut self, ale_action: i32) -> i32 {
        // SAFETY: live instance; ALE ignores actions outside its enum.
        unsafe { ale_sys::act(self.ale.0, ale_action) }
    }

    /// The current raw screen.
    pub fn raw_screen(&mut self) -> Frame {
        self.grab(1);
        self.frame_from(1)
    }

    /// ALE action ids of the agent's actions, in agent action order.
    pub fn ale_actions(&self) -> &[i32] {
        &self.actions
    }

    /// Snapshot of the emulator (without its RNG), for tests that replay a step by hand.
    pub fn snapshot(&self) -> Snapshot {
        // SAFETY: live instance; the returned state is owned by the Snapshot.
        Snapshot(unsafe { ale_sys::cloneState(self.ale.0) })
    }

    pub fn restore(&mut self, snapshot: &Snapshot) {
        // SAFETY: both pointers are live.
        unsafe { ale_sys::restoreState(self.ale.0, snapshot.0) }
    }

    fn game_over(&self) -> bool {
        // SAFETY: live instance.
        unsafe { ale_sys::game_over(self.ale.0) }
    }
}

/// The adapter's own part of [`Env::save_state`]; ALE's serialised system state follows it.
#[derive(serde::Serialize, serde::Deserialize)]
struct SavedAdapter {
    /// `describe()` of the env that saved it: a state only restores under the same protocol.
    protocol: String,
    rng: ChaCha8Rng,
    episode_frames: u64,
    lives: i32,
    started: bool,
}

/// Magic of a saved Atari state: `OCTA`, a layout version, then the header's length (u32 LE),
/// the header (JSON) and ALE's bytes.
const STATE_MAGIC: &[u8; 5] = b"OCTA\x01";

/// An emulator state from [`AtariEnv::snapshot`].
pub struct Snapshot(*mut ale_sys::ALEState);

impl Drop for Snapshot {
    fn drop(&mut self) {
        // SAFETY: created by cloneState, deleted once.
        unsafe { ale_sys::deleteState(self.0) }
    }
}

impl Env for AtariEnv {
    fn action_space(&self) -> ActionSpace {
        ActionSpace::Discrete(self.actions.len())
    }

    fn action_names(&self) -> Vec<String> {
        self.actions
            .iter()
            .map(|&a| {
                ACTION_NAMES
                    .get(a as usize)
                    .map_or_else(|| format!("ALE_{a}"), |s| s.to_string())
            })
            .collect()
    }

    fn frame_size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<Observation, EnvError> {
        if let Some(seed) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(seed);
            self.load(seed);
        }
        // SAFETY: live instance.
        unsafe { ale_sys::reset_game(self.ale.0) };
        self.episode_frames = 0;
        if self.config.noop_max > 0 {
            let noops = self.rng.random_range(1..=self.config.noop_max);
            for _ in 0..noops {
                self.raw_act(NOOP);
                self.episode_frames += 1;
                if self.game_over() {
                    // SAFETY: live instance.
                    unsafe { ale_sys::reset_game(self.ale.0) };
                }
            }
        }
        self.lives = self.lives();
        self.started = true;
        self.grab(1);
        Ok(Observation {
            frame: self.frame_from(1),
        })
    }

    fn step(&mut self, action: &Action) -> Result<Step, EnvError> {
        if !self.started {
            return Err(EnvError::NotReset);
        }
        let ale_action = match *action {
            Action::Discrete(a) if a < self.actions.len() => self.actions[a],
            _ => {
                return Err(EnvError::InvalidAction {
                    action: action.clone(),
                    space: self.action_space(),
                });
            }
        };
        let skip = self.config.frame_skip as usize;
        let mut reward = 0i64;
        let mut have_previous = false;
        let mut terminated = false;
        for i in 0..skip {
            reward += i64::from(self.raw_act(ale_action));
            self.episode_frames += 1;
            terminated = self.game_over();
            if i + 2 == skip {
                self.grab(0);
                have_previous = true;
            }
            if i + 1 == skip || terminated {
                self.grab(1);
            }
            if terminated {
                break;
            }
        }
        let mut frame = self.frame_from(1);
        if have_previous {
            for (o, p) in frame.data.iter_mut().zip(&self.screens[0]) {
                *o = (*o).max(*p);
            }
        }
        let lives = self.lives();
        let life_lost = lives < self.lives;
        self.lives = lives;
        let truncated = !terminated && self.episode_frames >= self.config.max_episode_frames;
        if terminated || truncated {
            self.started = false;
        }
        Ok(Step {
            observation: Observation { frame },
            reward: reward as f32,
            terminated,
            truncated,
            life_lost,
        })
    }

    /// ALE's system state (emulator and ALE's RNG, which sticky actions draw from), encoded,
    /// behind the adapter's counters and no-op RNG. One thing ALE 0.6 leaves out of it: the
    /// last action it applied, which a sticky repeat (`repeat_action_probability > 0`) reuses.
    /// A restored emulator holds NOOP there, so with sticky actions the first raw frame after a
    /// restore can differ; without them (the default, the paper's protocol) it is exact.
    fn save_state(&self) -> Result<Option<Vec<u8>>, EnvError> {
        let header = serde_json::to_vec(&SavedAdapter {
            protocol: self.describe(),
            rng: self.rng.clone(),
            episode_frames: self.episode_frames,
            lives: self.lives,
            started: self.started,
        })
        .expect("adapter state serialises");
        // SAFETY: live instance; the state is deleted below, after encoding.
        let ale = unsafe {
            let state = ale_sys::cloneSystemState(self.ale.0);
            let len = ale_sys::encodeStateLen(state);
            let mut buf = vec![0u8; len.max(0) as usize];
            ale_sys::encodeState(state, buf.as_mut_ptr().cast(), len);
            ale_sys::deleteState(state);
            buf
        };
        let mut out = Vec::with_capacity(STATE_MAGIC.len() + 4 + header.len() + ale.len());
        out.extend_from_slice(STATE_MAGIC);
        out.extend_from_slice(&(header.len() as u32).to_le_bytes());
        out.extend_from_slice(&header);
        out.extend_from_slice(&ale);
        Ok(Some(out))
    }

    fn restore_state(&mut self, state: &[u8]) -> Result<(), EnvError> {
        let bad = |why: &str| EnvError::State(format!("not an Atari state ({why})"));
        let rest = state
            .strip_prefix(STATE_MAGIC.as_slice())
            .ok_or_else(|| bad("wrong magic or layout version"))?;
        let (len, rest) = rest.split_at_checked(4).ok_or_else(|| bad("truncated"))?;
        let len = u32::from_le_bytes(len.try_into().expect("4 bytes")) as usize;
        let (header, ale) = rest.split_at_checked(len).ok_or_else(|| bad("truncated"))?;
        let saved: SavedAdapter =
            serde_json::from_slice(header).map_err(|e| bad(&format!("header: {e}")))?;
        if saved.protocol != self.describe() {
            return Err(EnvError::State(format!(
                "saved by `{}`, restored into `{}`",
                saved.protocol,
                self.describe()
            )));
        }
        if ale.is_empty() || ale.len() > i32::MAX as usize {
            return Err(bad("no emulator state"));
        }
        // SAFETY: live instance; ALE decodes a buffer the same build encoded (the checkpoint's
        // checksum guards against damage); the decoded state is deleted after use.
        unsafe {
            let st = ale_sys::decodeState(ale.as_ptr().cast(), ale.len() as i32);
            if st.is_null() {
                return Err(bad("ALE could not decode it"));
            }
            ale_sys::restoreSystemState(self.ale.0, st);
            ale_sys::deleteState(st);
        }
        self.rng = saved.rng;
        self.episode_frames = saved.episode_frames;
        self.lives = saved.lives;
        self.started = saved.started;
        Ok(())
    }

    fn describe(&self) -> String {
        format!(
            "atari {} (ALE 0.6.0, repeat_action_probability {}, frame skip {}, no-ops 1..={}, time limit {} frames, {} action set)",
            self.game,
            self.config.repeat_action_probability,
            self.config.frame_skip,
            self.config.noop_max,
            self.config.max_episode_frames,
            if self.config.full_action_space {
                "full"
            } else {
                "minimal"
            }
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env(game: &str) -> AtariEnv {
        AtariEnv::new(&EnvSection {
            game: game.into(),
            ..EnvSection::default()
        })
        .unwrap()
    }

    #[test]
    fn pong_has_its_minimal_action_set_and_frame() {
        let e = env("pong");
        assert_eq!(
            e.action_names(),
            ["NOOP", "FIRE", "RIGHT", "LEFT", "RIGHTFIRE", "LEFTFIRE"]
        );
        assert_eq!(e.frame_size(), (160, 210));
    }

    #[test]
    fn a_step_is_four_raw_frames_and_the_max_of_the_last_two() {
        let mut e = env("breakout");
        e.reset(Some(3)).unwrap();
        for t in 0..40 {
            let a = t % e.actions.len();
            let snap = e.snapshot();
            let before = e.ale_frame_number();
            let step = e.step(&Action::Discrete(a)).unwrap();
            assert!(!step.terminated);
            assert_eq!(e.ale_frame_number() - before, 4);

            // Replay the same four raw frames by hand.
            let mut e_rewards = 0;
            e.restore(&snap);
            let ale_a = e.actions[a];
            let mut screens = Vec::new();
            for _ in 0..4 {
                e_rewards += e.raw_act(ale_a);
                screens.push(e.raw_screen());
            }
            let expected: Vec<u8> = screens[2]
                .data
                .iter()
                .zip(&screens[3].data)
                .map(|(a, b)| *a.max(b))
                .collect();
            assert_eq!(step.observation.frame.data, expected, "step {t}");
            assert_eq!(step.reward, e_rewards as f32);
        }
    }

    #[test]
    fn noop_draws_stay_in_range() {
        let mut e = env("pong");
        let mut seen = std::collections::BTreeSet::new();
        // Each seeded reset reloads the ROM (about a third of a second in a test build), so 100
        // seeds rather than more.
        for seed in 0..100 {
            e.reset(Some(seed)).unwrap();
            assert!((1..=30).contains(&e.episode_frames), "{}", e.episode_frames);
            seen.insert(e.episode_frames);
        }
        // 100 uniform draws from 30 values: 29 distinct on average, fewer than 25 about once
        // in 10,000 seed sets (simulated).
        assert!(
            seen.len() >= 25,
            "only {} distinct no-op counts",
            seen.len()
        );
    }

    #[test]
    fn invalid_action_and_step_before_reset_are_errors() {
        let mut e = env("pong");
        assert!(matches!(
            e.step(&Action::Discrete(0)),
            Err(EnvError::NotReset)
        ));
        e.reset(Some(0)).unwrap();
        assert!(matches!(
            e.step(&Action::Discrete(6)),
            Err(EnvError::InvalidAction { .. })
        ));
    }

    #[test]
    fn time_limit_truncates() {
        let mut e = AtariEnv::new(&EnvSection {
            max_episode_frames: 100,
            noop_max: 0,
            ..EnvSection::default()
        })
        .unwrap();
        e.reset(Some(0)).unwrap();
        let mut steps = 0;
        loop {
            steps += 1;
            let s = e.step(&Action::Discrete(0)).unwrap();
            assert!(!s.terminated);
            if s.truncated {
                break;
            }
        }
        assert_eq!(steps, 25);
    }

    /// Runs `steps` seeded random steps and returns every observation, rewards and flags.
    fn rollout(e: &mut AtariEnv, seed: u64, steps: usize) -> Vec<(Vec<u8>, f32, bool, bool)> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed + 1);
        let mut out = vec![(e.reset(Some(seed)).unwrap().frame.data, 0.0, false, false)];
        for _ in 0..steps {
            let a = rng.random_range(0..e.actions.len());
            let s = e.step(&Action::Discrete(a)).unwrap();
            out.push((
                s.observation.frame.data,
                s.reward,
                s.terminated,
                s.life_lost,
            ));
            if s.terminated || s.truncated {
                e.reset(None).unwrap();
            }
        }
        out
    }

    #[test]
    fn same_seed_same_episode_in_two_instances() {
        let (mut a, mut b) = (env("breakout"), env("breakout"));
        let ra = rollout(&mut a, 11, 500);
        assert_eq!(ra, rollout(&mut b, 11, 500));
        // Reseeding an instance that has already played replays the same episode too.
        assert_eq!(ra, rollout(&mut a, 11, 500));
        assert_ne!(ra, rollout(&mut b, 12, 500));
    }

    #[test]
    fn a_restored_state_continues_the_same_episode() {
        let cfg = EnvSection {
            game: "breakout".into(),
            ..EnvSection::default()
        };
        let mut a = AtariEnv::new(&cfg).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        a.reset(Some(3)).unwrap();
        for _ in 0..40 {
            a.step(&Action::Discrete(rng.random_range(0..4))).unwrap();
        }
        let saved = a.save_state().unwrap().unwrap();
        let mut b = AtariEnv::new(&cfg).unwrap();
        b.restore_state(&saved).unwrap();
        assert_eq!(a.ale_frame_number(), b.ale_frame_number());
        // Through a game over and the next episode's no-ops.
        let mut resets = 0;
        for i in 0..1500 {
            let act = Action::Discrete(rng.random_range(0..4));
            let (sa, sb) = (a.step(&act).unwrap(), b.step(&act).unwrap());
            assert_eq!(sa, sb, "step {i}");
            if sa.terminated || sa.truncated {
                assert_eq!(a.reset(None).unwrap(), b.reset(None).unwrap());
                resets += 1;
            }
        }
        assert!(resets > 0, "no episode ended in 1500 random steps");
        // Bit for bit, ALE's RNG included.
        assert!(a.save_state().unwrap() == b.save_state().unwrap());
        // Another game's state, or damaged bytes, are errors.
        let mut pong = env("pong");
        let err = pong.restore_state(&saved).unwrap_err().to_string();
        assert!(err.contains("restored into"), "{err}");
        assert!(b.restore_state(&saved[..8]).is_err());
        assert!(b.restore_state(b"junk").is_err());
    }

    #[test]
    fn breakout_loses_lives_without_ending() {
        let mut e = env("breakout");
        e.reset(Some(5)).unwrap();
        let start_lives = e.lives();
        assert_eq!(start_lives, 5);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut lost = 0;
        for _ in 0..5000 {
            let s = e.step(&Action::Discrete(rng.random_range(0..4))).unwrap();
            if s.life_lost {
                lost += 1;
                if !s.terminated {
                    assert_eq!(e.lives(), start_lives - lost);
                    assert!(!s.truncated);
                    return;
                }
            }
            assert!(!s.terminated, "game over before any life-loss step");
        }
        panic!("no life lost in 5000 random steps");
    }
}
