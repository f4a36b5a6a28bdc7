//! The toy game, catch: a ball a few pixels wide falls from the top, drifting sideways and
//! bouncing off the walls; the paddle at the bottom catches it (+1) or misses it (-1), and the
//! next ball starts. The background is a band pattern that scrolls and changes colour every
//! step, so most of a frame's pixel variance is background. It exists to show cheaply the
//! paper's claim: small decisive objects are lost by pixel reconstruction and kept by object
//! features. Object ids: 1 = ball, 2 = paddle.

use super::frame::Frame;
use super::interface::{Action, ActionSpace, Env, EnvError, Observation, Step};
use crate::config::CatchSection;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const BALL_COLOUR: [u8; 3] = [255, 255, 255];
const PADDLE_COLOUR: [u8; 3] = [255, 220, 0];

/// The catch game. Serialised whole for [`Env::save_state`]: every field is state.
#[derive(serde::Serialize, serde::Deserialize)]
pub struct CatchEnv {
    cfg: CatchSection,
    rng: ChaCha8Rng,
    /// Ball top-left corner and horizontal velocity, in pixels.
    ball: (i32, i32),
    drift: i32,
    paddle_x: i32,
    balls_left: u32,
    t: u32,
    started: bool,
}

impl CatchEnv {
    pub fn new(cfg: &CatchSection) -> Self {
        Self {
            cfg: cfg.clone(),
            rng: ChaCha8Rng::seed_from_u64(0),
            ball: (0, 0),
            drift: 0,
            paddle_x: 0,
            balls_left: 0,
            t: 0,
            started: false,
        }
    }

    fn size(&self) -> i32 {
        self.cfg.size as i32
    }

    fn paddle_y(&self) -> i32 {
        self.size() - self.cfg.paddle_height as i32 - 2
    }

    fn spawn_ball(&mut self) {
        let max_x = self.size() - self.cfg.ball_size as i32;
        let d = self.cfg.max_drift as i32;
        self.ball = (self.rng.random_range(0..=max_x), 0);
        self.drift = self.rng.random_range(-d..=d);
    }

    fn render(&self) -> Frame {
        let n = self.cfg.size as usize;
        let mut f = Frame::new(n, n);
        if self.cfg.background {
            // Diagonal bands that scroll two pixels a step while their two colours cycle,
            // so consecutive frames differ almost everywhere.
            let phase = self.t as usize;
            let hue = |k: usize| -> [u8; 3] {
                let a = ((phase * 2 + k * 40) % 160) as u8;
                [60 + a / 2, 40 + (160 - a) / 2, 90 + (a % 80)]
            };
            let (c0, c1) = (hue(0), hue(2));
            for y in 0..n {
                for x in 0..n {
                    let band = ((x + y + 2 * phase) / 12) % 2;
                    let c = if band == 0 { c0 } else { c1 };
                    let i = (y * n + x) * 3;
                    f.data[i..i + 3].copy_from_slice(&c);
                }
            }
        }
        for (id, colour) in [(1, BALL_COLOUR), (2, PADDLE_COLOUR)] {
            let (x0, y0, w, h) = self.object_rect(id);
            for y in y0..y0 + h {
                for x in x0..x0 + w {
                    let i = (y * n + x) * 3;
                    f.data[i..i + 3].copy_from_slice(&colour);
                }
            }
        }
        f
    }

    /// `(x, y, width, height)` of object `id`, clipped to the frame.
    fn object_rect(&self, id: u8) -> (usize, usize, usize, usize) {
        let n = self.size();
        let (x, y, w, h) = match id {
            1 => (
                self.ball.0,
                self.ball.1,
                self.cfg.ball_size as i32,
                self.cfg.ball_size as i32,
            ),
            _ => (
                self.paddle_x,
                self.paddle_y(),
                self.cfg.paddle_width as i32,
                self.cfg.paddle_height as i32,
            ),
        };
        let (x0, y0) = (x.clamp(0, n), y.clamp(0, n));
        let (x1, y1) = ((x + w).clamp(0, n), (y + h).clamp(0, n));
        (
            x0 as usize,
            y0 as usize,
            (x1 - x0) as usize,
            (y1 - y0) as usize,
        )
    }
}

impl Env for CatchEnv {
    fn action_space(&self) -> ActionSpace {
        if self.cfg.keys {
            ActionSpace::MultiBinary(2)
        } else {
            ActionSpace::Discrete(3)
        }
    }

    fn action_names(&self) -> Vec<String> {
        if self.cfg.keys {
            vec!["LEFT".into(), "RIGHT".into()]
        } else {
            vec!["NOOP".into(), "LEFT".into(), "RIGHT".into()]
        }
    }

    fn frame_size(&self) -> (usize, usize) {
        (self.cfg.size as usize, self.cfg.size as usize)
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<Observation, EnvError> {
        if let Some(seed) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(seed);
        }
        self.paddle_x = (self.size() - self.cfg.paddle_width as i32) / 2;
        self.balls_left = self.cfg.balls;
        self.t = self.rng.random_range(0..1000);
        self.spawn_ball();
        self.started = true;
        Ok(Observation {
            frame: self.render(),
        })
    }

    fn step(&mut self, action: &Action) -> Result<Step, EnvError> {
        if !self.started {
            return Err(EnvError::NotReset);
        }
        let speed = self.cfg.paddle_speed as i32;
        let dx = match *action {
            Action::Discrete(0) if !self.cfg.keys => 0,
            Action::Discrete(1) if !self.cfg.keys => -speed,
            Action::Discrete(2) if !self.cfg.keys => speed,
            // Bit 0 holds LEFT, bit 1 RIGHT; both cancel.
            Action::MultiBinary(m) if self.cfg.keys && m < 4 => match m {
                1 => -speed,
                2 => speed,
                _ => 0,
            },
            _ => {
                return Err(EnvError::InvalidAction {
                    action: action.clone(),
                    space: self.action_space(),
                });
            }
        };
        let n = self.size();
        let pw = self.cfg.paddle_width as i32;
        self.paddle_x = (self.paddle_x + dx).clamp(0, n - pw);
        let bs = self.cfg.ball_size as i32;
        let mut x = self.ball.0 + self.drift;
        if x < 0 || x > n - bs {
            self.drift = -self.drift;
            x = x.clamp(0, n - bs);
        }
        self.ball = (x, self.ball.1 + self.cfg.fall_speed as i32);
        self.t += 1;

        let mut reward = 0.0;
        let mut terminated = false;
        if self.ball.1 + bs >= self.paddle_y() {
            let caught = self.ball.0 + bs > self.paddle_x && self.ball.0 < self.paddle_x + pw;
            reward = if caught { 1.0 } else { -1.0 };
            self.balls_left -= 1;
            if self.balls_left == 0 {
                terminated = true;
                self.started = false;
            } else {
                self.spawn_ball();
            }
        }
        Ok(Step {
            observation: Observation {
                frame: self.render(),
            },
            reward,
            terminated,
            truncated: false,
            life_lost: false,
        })
    }

    fn describe(&self) -> String {
        let c = &self.cfg;
        format!(
            "catch {}x{} (ball {}px, paddle {}x{}px, {} balls per episode, background {})",
            c.size,
            c.size,
            c.ball_size,
            c.paddle_width,
            c.paddle_height,
            c.balls,
            if c.background { "on" } else { "off" }
        )
    }

    fn save_state(&self) -> Result<Option<Vec<u8>>, EnvError> {
        Ok(Some(
            serde_json::to_vec(self).expect("catch state serialises"),
        ))
    }

    fn restore_state(&mut self, state: &[u8]) -> Result<(), EnvError> {
        let saved: CatchEnv = serde_json::from_slice(state)
            .map_err(|e| EnvError::State(format!("not a catch state ({e})")))?;
        if saved.cfg != self.cfg {
            return Err(EnvError::State(
                "the catch state was saved with different env.catch settings".into(),
            ));
        }
        *self = saved;
        Ok(())
    }

    fn object_masks(&self) -> Option<Vec<u8>> {
        let n = self.cfg.size as usize;
        let mut mask = vec![0u8; n * n];
        for id in [1u8, 2] {
            let (x0, y0, w, h) = self.object_rect(id);
            for y in y0..y0 + h {
                mask[y * n + x0..y * n + x0 + w].fill(id);
            }
        }
        Some(mask)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn play(env: &mut CatchEnv, seed: u64, policy: impl Fn(&CatchEnv) -> usize) -> (f32, usize) {
        env.reset(Some(seed)).unwrap();
        let (mut ret, mut steps) = (0.0, 0);
        loop {
            let s = env.step(&Action::Discrete(policy(env))).unwrap();
            ret += s.reward;
            steps += 1;
            if s.terminated {
                return (ret, steps);
            }
        }
    }

    #[test]
    fn tracking_the_ball_wins_and_standing_still_loses() {
        let mut env = CatchEnv::new(&CatchSection::default());
        let (ret, steps) = play(&mut env, 1, |e| {
            let centre = e.paddle_x + e.cfg.paddle_width as i32 / 2;
            let ball = e.ball.0 + e.cfg.ball_size as i32 / 2;
            if ball < centre - 2 {
                1
            } else if ball > centre + 2 {
                2
            } else {
                0
            }
        });
        assert_eq!(ret, 10.0);
        let c = &env.cfg;
        let per_ball = (env.paddle_y() - c.ball_size as i32) / c.fall_speed as i32;
        assert!(steps >= 10 * per_ball as usize, "{steps}");
        // A still paddle under the centre catches about a fifth of the balls.
        let still: f32 = (0..20)
            .map(|seed| play(&mut env, seed, |_| 0).0)
            .sum::<f32>()
            / 20.0;
        assert!(
            still < -3.0,
            "a still paddle should miss most balls: mean {still}"
        );
    }

    #[test]
    fn masks_match_the_drawn_objects() {
        let mut env = CatchEnv::new(&CatchSection::default());
        let obs = env.reset(Some(3)).unwrap();
        let mask = env.object_masks().unwrap();
        let ball = mask.iter().filter(|&&m| m == 1).count();
        let paddle = mask.iter().filter(|&&m| m == 2).count();
        assert_eq!(ball, 16);
        assert_eq!(paddle, 20 * 4);
        for (i, &m) in mask.iter().enumerate() {
            let px = &obs.frame.data[i * 3..i * 3 + 3];
            match m {
                1 => assert_eq!(px, BALL_COLOUR),
                2 => assert_eq!(px, PADDLE_COLOUR),
                _ => {}
            }
        }
    }

    #[test]
    fn a_restored_state_continues_the_same_episode() {
        let keys = CatchSection {
            keys: true,
            ..CatchSection::default()
        };
        let mut a = CatchEnv::new(&keys);
        a.reset(Some(4)).unwrap();
        for i in 0..7u64 {
            a.step(&Action::MultiBinary(i % 3)).unwrap();
        }
        let saved = a.save_state().unwrap().unwrap();
        let mut b = CatchEnv::new(&keys);
        b.restore_state(&saved).unwrap();
        // Through the end of the episode and into the next one (the random stream too).
        for i in 0..300u64 {
            let (sa, sb) = (
                a.step(&Action::MultiBinary(i % 4)),
                b.step(&Action::MultiBinary(i % 4)),
            );
            assert_eq!(sa.unwrap(), sb.unwrap(), "step {i}");
            if !a.started {
                assert_eq!(a.reset(None).unwrap(), b.reset(None).unwrap());
            }
        }
        let mut other = CatchEnv::new(&CatchSection::default());
        let err = other.restore_state(&saved).unwrap_err().to_string();
        assert!(err.contains("different env.catch settings"), "{err}");
        assert!(other.restore_state(b"{").is_err());
    }

    #[test]
    fn deterministic_per_seed_and_background_moves() {
        let mut a = CatchEnv::new(&CatchSection::default());
        let mut b = CatchEnv::new(&CatchSection::default());
        let fa = a.reset(Some(9)).unwrap().frame;
        assert_eq!(fa, b.reset(Some(9)).unwrap().frame);
        let sa = a.step(&Action::Discrete(1)).unwrap();
        assert_eq!(sa, b.step(&Action::Discrete(1)).unwrap());
        let changed = fa
            .data
            .iter()
            .zip(&sa.observation.frame.data)
            .filter(|(x, y)| x != y)
            .count();
        assert!(
            changed > fa.data.len() / 4,
            "background should move: {changed}"
        );
    }
}
