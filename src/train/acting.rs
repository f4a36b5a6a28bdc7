//! Acting in the real environment, the one path that training, evaluation and the policy
//! benchmark share: perceive the frame ([`Perception`]: the resized visual input and the
//! object features), take NOOP on an episode's first step, else act from the history
//! ([`ActingHistory`]: the last `train.env_context` steps give the world model's hidden state),
//! and record the step. [`Player`] is the two together, as the trainer and `octorm eval` use
//! them.

use crate::agent::Agent;
use crate::config::{ActingContext, Config};
use crate::env::{AreaResize, Env, Frame};
use crate::model::{Latents, Observation, WorldModel, WorldModelConfig};
use crate::objects::{self, ObjectExtractor};
use anyhow::Context;
use burn::module::Module;
use burn::tensor::{Device, Int, Tensor, TensorData};
use rand_chacha::ChaCha8Rng;
use std::collections::VecDeque;

/// Turns environment frames into what the replay buffer and the models take: the resized
/// visual input and, with the object module on, the extractor's features.
pub struct Perception {
    resize: AreaResize,
    small: Frame,
    extractor: Option<Box<dyn ObjectExtractor>>,
    last: Option<objects::ObjectFrame>,
    pub obj_dim: usize,
}

/// One perceived step, host-side.
pub struct Perceived {
    /// `S * S * 3` RGB bytes, HWC.
    pub frame: Vec<u8>,
    /// `K * obj_dim` features (zeros for absent objects).
    pub objects: Vec<f32>,
    pub presence: Vec<bool>,
}

impl Perception {
    pub fn new(cfg: &Config, env: &dyn Env) -> anyhow::Result<Self> {
        let side = cfg.env.image_size as usize;
        let extractor = if cfg.world_model.modules.has_objects() {
            Some(
                objects::build(&cfg.objects)
                    .context("cannot build the object extractor")?
                    .context("the object module is on but objects.extractor is \"none\"")?,
            )
        } else {
            None
        };
        let obj_dim = extractor.as_ref().map_or(0, |e| e.feature_dim());
        Ok(Self {
            resize: AreaResize::new(env.frame_size(), (side, side)),
            small: Frame::new(side, side),
            extractor,
            last: None,
            obj_dim,
        })
    }

    /// What the extractor saw in the last perceived frame (for overlays).
    pub fn last_objects(&self) -> Option<&objects::ObjectFrame> {
        self.last.as_ref()
    }

    /// Call at every episode start.
    pub fn reset(&mut self) {
        if let Some(e) = self.extractor.as_mut() {
            e.reset();
        }
    }

    pub fn describe(&self) -> String {
        self.extractor
            .as_ref()
            .map_or_else(|| "no object extractor".into(), |e| e.describe())
    }

    /// The extractor's tracking state (`None` without an extractor), or why it is not saved.
    pub fn save_state(&self) -> Result<Option<Vec<u8>>, String> {
        match &self.extractor {
            None => Ok(None),
            Some(e) => e.save_state().map(Some).ok_or_else(|| {
                format!("the extractor does not save its memory ({})", e.describe())
            }),
        }
    }

    /// Restores [`save_state`](Self::save_state).
    pub fn restore_state(&mut self, state: Option<&[u8]>) -> Result<(), String> {
        match (&mut self.extractor, state) {
            (None, None) => Ok(()),
            (Some(e), Some(s)) => e.restore_state(s).map_err(|e| e.to_string()),
            (Some(_), None) => Err("the session has no extractor state".into()),
            (None, Some(_)) => {
                Err("the session has an extractor state but the run no extractor".into())
            }
        }
    }

    pub fn perceive(&mut self, frame: &Frame) -> anyhow::Result<Perceived> {
        self.resize.apply_into(frame, &mut self.small);
        let (objects, presence) = match self.extractor.as_mut() {
            Some(e) => {
                let o = e.extract(frame).context("object extraction failed")?;
                let out = (o.features.clone(), o.present.clone());
                self.last = Some(o);
                out
            }
            None => (Vec::new(), Vec::new()),
        };
        Ok(Perceived {
            frame: self.small.data.clone(),
            objects,
            presence,
        })
    }
}

/// What the agent remembers while it acts in the real environment: a short history of observations (or their
/// posterior samples) and actions gives the hidden state, the current observation's posterior
/// the latent (the same feature layout imagination uses). As the reference does, the default
/// ([`ActingContext::Reencode`]) encodes the whole context again every step, so the history is
/// seen through the current encoders; [`ActingContext::Cached`] keeps each step's sample from
/// when it was seen, and encodes one frame a step.
pub struct ActingHistory {
    pub(crate) history: VecDeque<(Remembered, i64)>,
    context: usize,
    pub(crate) mode: ActingContext,
}

/// One step of an [`ActingHistory`].
#[derive(Debug, Clone)]
pub enum Remembered {
    /// A `[1, 1, ...]` observation, encoded again each step.
    Observation(Observation),
    /// Its `[1, 1, ...]` posterior sample, kept.
    Latents(Latents),
}

impl ActingHistory {
    /// A history of the last `context` steps.
    pub fn new(context: usize, mode: ActingContext) -> Self {
        Self {
            history: VecDeque::new(),
            context,
            mode,
        }
    }

    /// Forgets the history (at every episode start).
    pub fn clear(&mut self) {
        self.history.clear();
    }

    /// Whether there is no history yet (an episode's first step).
    pub fn is_empty(&self) -> bool {
        self.history.is_empty()
    }

    /// Samples an action (the mode with `greedy`) for observation `obs` given the history;
    /// returns it with the observation's sample where that was computed on the way, which
    /// [`record`](Self::record) takes.
    ///
    /// # Panics
    /// With an empty history: the first step of an episode has no hidden state, and the
    /// protocol takes NOOP there.
    fn act(
        &mut self,
        wm: &WorldModel,
        agent: &Agent,
        obs: &Observation,
        rng: &mut ChaCha8Rng,
        greedy: bool,
    ) -> (u64, Option<Latents>) {
        let (logits, kept) = self.policy_logits(wm, agent, obs);
        let action = agent.config.policy.sample_host(&logits, greedy, rng);
        (action, kept)
    }

    /// The policy's logits for observation `obs` given the history (what [`step`](Self::step)
    /// samples from), with the observation's sample where the history keeps samples.
    ///
    /// # Panics
    /// With an empty history (see [`step`](Self::step)).
    pub fn policy_logits(
        &self,
        wm: &WorldModel,
        agent: &Agent,
        obs: &Observation,
    ) -> (Vec<f32>, Option<Latents>) {
        let device = obs
            .frames
            .as_ref()
            .map(|f| f.device())
            .or_else(|| obs.objects.as_ref().map(|o| o.device()))
            .expect("an observation part");
        let acts: Vec<i64> = self.history.iter().map(|(_, a)| *a).collect();
        let n = acts.len();
        let actions = Tensor::<2, Int>::from_data(TensorData::new(acts, [1, n]), &device);
        let observe = |context: &Latents| wm.observe(context, actions, &mut wm.single_pass_cache());
        let (hidden, current) = match self.mode {
            ActingContext::Reencode => {
                let mut steps: Vec<Observation> = self
                    .history
                    .iter()
                    .map(|(r, _)| match r {
                        Remembered::Observation(o) => o.clone(),
                        Remembered::Latents(_) => panic!("a re-encoding actor keeps observations"),
                    })
                    .collect();
                steps.push(obs.clone());
                let all = wm.encode(&Observation::cat_time(steps)).samples;
                (observe(&all.slice_time(0..n)), all.slice_time(n..n + 1))
            }
            ActingContext::Cached => {
                let hist: Vec<Latents> = self
                    .history
                    .iter()
                    .map(|(r, _)| match r {
                        Remembered::Latents(l) => l.clone(),
                        Remembered::Observation(_) => panic!("a caching actor keeps latents"),
                    })
                    .collect();
                let context = Latents::cat_time(hist);
                let encode = || wm.encode(obs).samples;
                if device == Device::flex() {
                    // The history's pass does not need this frame: on the CPU both at once, on
                    // the pool (alone, their products are too small to keep both threads busy;
                    // a GPU queues them anyway). Only the encoding draws random numbers, so the
                    // draws keep their order.
                    rayon::join(|| observe(&context), encode)
                } else {
                    (observe(&context), encode())
                }
            }
        };
        let [_, t, slots, d] = hidden.dims();
        let last = hidden.slice([0..1, t - 1..t, 0..slots, 0..d]);
        let features = wm
            .features(&current, last)
            .reshape([1, wm.config().feature_dim()]);
        let logits = agent
            .nets
            .actor
            .valid()
            .forward(features)
            .into_data()
            .convert::<f32>()
            .try_to_vec::<f32>()
            .expect("f32 logits");
        let kept = (self.mode == ActingContext::Cached).then_some(current);
        (logits, kept)
    }

    /// Appends a step to the history: the observation, or its posterior sample (`latents`
    /// when [`act`](Self::act) returned it, else encoded here).
    fn record(&mut self, wm: &WorldModel, obs: Observation, latents: Option<Latents>, action: i64) {
        let step = match self.mode {
            ActingContext::Reencode => Remembered::Observation(obs),
            ActingContext::Cached => {
                Remembered::Latents(latents.unwrap_or_else(|| wm.encode(&obs).samples))
            }
        };
        self.history.push_back((step, action));
        while self.history.len() > self.context {
            self.history.pop_front();
        }
    }

    /// One acting step for the observation `obs`: NOOP (action 0) on an episode's first step,
    /// where there is no history to give a hidden state, as the protocol says; otherwise what
    /// `choose` decides (called only then, so it draws from `rng` only then): the policy's
    /// sample or mode, or an action chosen outside it. The step then joins the history.
    pub fn step(
        &mut self,
        wm: &WorldModel,
        agent: &Agent,
        obs: Observation,
        rng: &mut ChaCha8Rng,
        choose: impl FnOnce(&mut ChaCha8Rng) -> Choice,
    ) -> u64 {
        let (action, latents) = if self.is_empty() {
            (0, None)
        } else {
            match choose(rng) {
                Choice::Policy { greedy } => self.act(wm, agent, &obs, rng, greedy),
                Choice::Given(action) => (action, None),
            }
        };
        self.record(wm, obs, latents, action as i64);
        action
    }
}

/// One observation as a `[1, 1, ...]` model input.
pub fn single_observation(p: &Perceived, cfg: &WorldModelConfig, device: &Device) -> Observation {
    let s = cfg.image_size;
    let mut chw = Vec::with_capacity(3 * s * s);
    crate::replay::push_chw(&p.frame, &mut chw);
    Observation {
        objects: cfg.modules.has_objects().then(|| {
            Tensor::from_data(
                TensorData::new(p.objects.clone(), [1, 1, cfg.num_objects, cfg.obj_dim]),
                device,
            )
        }),
        frames: cfg
            .modules
            .has_visual()
            .then(|| Tensor::from_data(TensorData::new(chw, [1, 1, 3, s, s]), device)),
    }
}

/// How a step that is not an episode's first chooses its action.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Choice {
    /// The actor's: its mode with `greedy`, else a sample.
    Policy { greedy: bool },
    /// This action, chosen outside the policy (random before warm-up, or epsilon-greedy).
    Given(u64),
}

/// The agent playing the real environment: its perception and its acting history.
pub struct Player {
    pub perception: Perception,
    pub history: ActingHistory,
}

impl Player {
    /// A player for `env` as the config says (the extractor it names, `train.env_context` and
    /// `train.acting_context`).
    pub fn new(cfg: &Config, env: &dyn Env) -> anyhow::Result<Self> {
        Ok(Self {
            perception: Perception::new(cfg, env)?,
            history: ActingHistory::new(cfg.train.env_context, cfg.train.acting_context),
        })
    }

    /// Forgets the episode: the extractor's memory and the acting history (at every episode
    /// start).
    pub fn begin_episode(&mut self) {
        self.perception.reset();
        self.history.clear();
    }

    /// Perceives `frame` and chooses the action (see [`ActingHistory::step`]) with the world
    /// model and agent in inference mode on `device`; returns the perceived step, which the
    /// replay stores, and the action.
    pub fn act(
        &mut self,
        frame: &Frame,
        wm: &WorldModel,
        agent: &Agent,
        device: &Device,
        rng: &mut ChaCha8Rng,
        choose: impl FnOnce(&mut ChaCha8Rng) -> Choice,
    ) -> anyhow::Result<(Perceived, u64)> {
        let perceived = self.perception.perceive(frame)?;
        let obs = single_observation(&perceived, wm.config(), device);
        let action = self.history.step(wm, agent, obs, rng, choose);
        Ok((perceived, action))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agent::AgentConfig;
    use crate::agent::policy::PolicyKind;
    use crate::model::ModuleSelection;
    use crate::model::world_model::tests::tiny_config;
    use rand::SeedableRng;

    fn observation(cfg: &WorldModelConfig, value: u8, device: &Device) -> Observation {
        let side = cfg.image_size;
        let perceived = Perceived {
            frame: vec![value; side * side * 3],
            objects: vec![f32::from(value) / 255.0; cfg.num_objects * cfg.obj_dim],
            presence: vec![true; cfg.num_objects],
        };
        single_observation(&perceived, cfg, device)
    }

    #[test]
    fn an_episode_starts_with_noop_then_takes_the_choice_within_its_context() {
        let device = Device::flex();
        device.seed(1);
        let cfg = tiny_config(ModuleSelection::Both);
        let wm = cfg.init(&device);
        let agent_cfg = AgentConfig {
            hidden: 16,
            layers: 2,
            critic_bins: 15,
            ..AgentConfig::paper(cfg.feature_dim(), PolicyKind::Categorical(3))
        };
        let agent = Agent::new(agent_cfg, &device);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        for mode in [ActingContext::Reencode, ActingContext::Cached] {
            let mut history = ActingHistory::new(2, mode);
            let mut asked = 0;
            let mut given = |_: &mut ChaCha8Rng| {
                asked += 1;
                Choice::Given(2)
            };
            let first = history.step(
                &wm,
                &agent,
                observation(&cfg, 1, &device),
                &mut rng,
                &mut given,
            );
            assert_eq!(first, 0, "{mode:?}: NOOP on the first step");
            for v in 2..5 {
                let obs = observation(&cfg, v, &device);
                assert_eq!(history.step(&wm, &agent, obs, &mut rng, &mut given), 2);
            }
            assert_eq!(asked, 3, "{mode:?}: asked on every step but the first");
            assert_eq!(history.history.len(), 2, "{mode:?}: the context's length");
            let greedy = Choice::Policy { greedy: true };
            let obs = observation(&cfg, 5, &device);
            assert!(history.step(&wm, &agent, obs, &mut rng, |_| greedy) < 3);
            history.clear();
            let obs = observation(&cfg, 6, &device);
            let unasked = |_: &mut ChaCha8Rng| -> Choice { panic!("asked on a first step") };
            assert_eq!(history.step(&wm, &agent, obs, &mut rng, unasked), 0);
        }
    }
}
