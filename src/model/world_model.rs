//! The world model put together: encode observations to categorical latents, turn latents and
//! actions into tokens, run the spatial-temporal transformer, read priors, reward and termination
//! from its hidden states, compute the losses, and imagine forward with a key/value cache.

use burn::module::Module;
use burn::tensor::activation::sigmoid;
use burn::tensor::{Device, Int, Tensor, TensorData};

use super::config::{Backbone, KeyEncoding, WorldModelConfig};
use super::error::ModelError;
use super::heads::{MlpDecoder, ObjectPriorHead, QueryHead, VisualPriorHead};
use super::latent::{object_kl_loss, straight_through_sample, visual_kl_loss};
use super::losses::binary_cross_entropy_with_logits;
use super::object_vae::ObjectVae;
use super::stems::TokenStem;
use super::transformer::{KvCache, SpatialTemporalTransformer};
use super::visual_vae::VisualVae;

/// Observations of a batch of sequences; each part is present exactly when its module is on.
#[derive(Debug, Clone)]
pub struct Observation {
    /// Object features, `[batch, time, objects, obj_dim]` (a lost object is all zeros).
    pub objects: Option<Tensor<4>>,
    /// Frames, `[batch, time, channels, image_size, image_size]`, values in [0, 1].
    pub frames: Option<Tensor<5>>,
}

impl Observation {
    /// Observations `[b, t_i, ...]` joined along time.
    pub fn cat_time(parts: Vec<Observation>) -> Self {
        let objects: Option<Vec<Tensor<4>>> = parts.iter().map(|p| p.objects.clone()).collect();
        let frames: Option<Vec<Tensor<5>>> = parts.iter().map(|p| p.frames.clone()).collect();
        Self {
            objects: objects.map(|o| Tensor::cat(o, 1)),
            frames: frames.map(|f| Tensor::cat(f, 1)),
        }
    }

    /// `[batch, time]` of whichever part is present.
    pub fn batch_time(&self) -> Option<[usize; 2]> {
        match (&self.objects, &self.frames) {
            (Some(o), _) => {
                let [b, t, _, _] = o.dims();
                Some([b, t])
            }
            (None, Some(f)) => {
                let [b, t, _, _, _] = f.dims();
                Some([b, t])
            }
            (None, None) => None,
        }
    }
}

/// One training batch of sequences.
#[derive(Debug, Clone)]
pub struct WorldModelBatch {
    /// What was observed at each step.
    pub observation: Observation,
    /// Action taken at each step (index into the action set), `[batch, time]`.
    pub actions: Tensor<2, Int>,
    /// Reward received after each step's action, `[batch, time]`.
    pub rewards: Tensor<2>,
    /// 1 where the step ended the episode (or lost a life), else 0, `[batch, time]`.
    pub terminations: Tensor<2>,
}

/// Latent samples, flattened per token; each part present exactly when its module is on.
#[derive(Debug, Clone)]
pub struct Latents {
    /// `[batch, time, objects, object_categoricals * object_classes]`
    pub objects: Option<Tensor<4>>,
    /// `[batch, time, visual_categoricals * visual_classes]`
    pub visual: Option<Tensor<3>>,
}

impl Latents {
    /// The steps `range` of every part.
    pub fn slice_time(&self, range: std::ops::Range<usize>) -> Self {
        Self {
            objects: self.objects.as_ref().map(|o| {
                let [b, _, k, z] = o.dims();
                o.clone().slice([0..b, range.clone(), 0..k, 0..z])
            }),
            visual: self.visual.as_ref().map(|v| {
                let [b, _, z] = v.dims();
                v.clone().slice([0..b, range.clone(), 0..z])
            }),
        }
    }

    /// Concatenation along time.
    pub fn cat_time(parts: Vec<Latents>) -> Self {
        let objects: Option<Vec<Tensor<4>>> = parts.iter().map(|p| p.objects.clone()).collect();
        let visual: Option<Vec<Tensor<3>>> = parts.iter().map(|p| p.visual.clone()).collect();
        Self {
            objects: objects.map(|o| Tensor::cat(o, 1)),
            visual: visual.map(|v| Tensor::cat(v, 1)),
        }
    }

    /// The same latents cut from the autodiff graph.
    pub fn detach(self) -> Self {
        Self {
            objects: self.objects.map(Tensor::detach),
            visual: self.visual.map(Tensor::detach),
        }
    }
}

/// Posterior distributions (log-probabilities) of the observed steps and their samples.
#[derive(Debug, Clone)]
pub struct Posterior {
    /// `[batch, time, objects, object_categoricals, object_classes]`
    pub objects: Option<Tensor<5>>,
    /// `[batch, time, visual_categoricals, visual_classes]`
    pub visual: Option<Tensor<4>>,
    /// Straight-through samples.
    pub samples: Latents,
}

/// Prior distributions (log-probabilities) over the next step's latents.
#[derive(Debug, Clone)]
pub struct Priors {
    /// `[batch, time, objects, object_categoricals, object_classes]`
    pub objects: Option<Tensor<5>>,
    /// `[batch, time, visual_categoricals, visual_classes]`
    pub visual: Option<Tensor<4>>,
}

/// Everything a training forward pass computes.
#[derive(Debug, Clone)]
pub struct WorldModelOutput {
    /// Posterior of every step.
    pub posterior: Posterior,
    /// Hidden states, `[batch, time, slots, d_model]` (objects first, then the visual token).
    pub hidden: Tensor<4>,
    /// Prior of step t+1 read from the hidden state of step t.
    pub priors: Priors,
    /// Reconstructed object features, `[batch, time, objects, obj_dim]`.
    pub reconstructed_objects: Option<Tensor<4>>,
    /// Reconstructed frames, `[batch, time, channels, size, size]`.
    pub reconstructed_frames: Option<Tensor<5>>,
    /// Two-hot reward logits, `[batch, time, reward_bins]`.
    pub reward_logits: Tensor<3>,
    /// Termination logits, `[batch, time]`.
    pub termination_logits: Tensor<2>,
}

/// The loss terms of one batch, each `[1]`. Terms of a module that is off are zero.
#[derive(Debug, Clone)]
pub struct WorldModelLosses {
    /// Weighted sum that is minimised.
    pub total: Tensor<1>,
    /// Object-feature squared error, summed over features.
    pub reconstruction_objects: Tensor<1>,
    /// Frame squared error, summed over pixels.
    pub reconstruction_visual: Tensor<1>,
    /// Two-hot reward cross-entropy.
    pub reward: Tensor<1>,
    /// Termination binary cross-entropy.
    pub termination: Tensor<1>,
    /// Object dynamics KL after free bits.
    pub dynamics_objects: Tensor<1>,
    /// Visual dynamics KL after free bits.
    pub dynamics_visual: Tensor<1>,
    /// Object representation KL after free bits.
    pub representation_objects: Tensor<1>,
    /// Visual representation KL after free bits.
    pub representation_visual: Tensor<1>,
    /// Object KL before free bits.
    pub kl_objects: Tensor<1>,
    /// Visual KL before free bits.
    pub kl_visual: Tensor<1>,
}

impl WorldModelLosses {
    /// Metric names, in the order of [`to_scalars`](Self::to_scalars).
    pub const NAMES: [&'static str; 11] = [
        "world_model/total_loss",
        "world_model/reconstruction_objects_loss",
        "world_model/reconstruction_visual_loss",
        "world_model/reward_loss",
        "world_model/termination_loss",
        "world_model/dynamics_objects_loss",
        "world_model/dynamics_visual_loss",
        "world_model/representation_objects_loss",
        "world_model/representation_visual_loss",
        "world_model/kl_objects",
        "world_model/kl_visual",
    ];

    /// All terms read back to the host in one transfer, named for logging.
    pub fn to_scalars(&self) -> Vec<(&'static str, f32)> {
        let all = Tensor::cat(
            vec![
                self.total.clone(),
                self.reconstruction_objects.clone(),
                self.reconstruction_visual.clone(),
                self.reward.clone(),
                self.termination.clone(),
                self.dynamics_objects.clone(),
                self.dynamics_visual.clone(),
                self.representation_objects.clone(),
                self.representation_visual.clone(),
                self.kl_objects.clone(),
                self.kl_visual.clone(),
            ],
            0,
        )
        .detach();
        let values = all
            .into_data()
            .convert::<f32>()
            .try_to_vec::<f32>()
            .expect("loss values are f32");
        Self::NAMES.iter().copied().zip(values).collect()
    }
}

/// The imagination state: the key/value cache, the latest latents (to be fed with the next
/// action) and the hidden state of the last step taken.
#[derive(Debug, Clone)]
pub struct ImaginationState {
    /// Keys and values of every step so far.
    pub cache: KvCache,
    /// Latents of the current step (sampled from the prior), time axis of length 1.
    pub latents: Latents,
    /// Hidden state of the previous step, `[batch, 1, slots, d_model]`.
    pub hidden: Tensor<4>,
}

/// What one imagined step produced.
#[derive(Debug, Clone)]
pub struct ImaginedStep {
    /// Latents of the next step, sampled from the prior (time axis of length 1).
    pub latents: Latents,
    /// Hidden state of the step just taken, `[batch, 1, slots, d_model]`.
    pub hidden: Tensor<4>,
    /// Predicted reward of the step just taken, `[batch]`.
    pub reward: Tensor<1>,
    /// Predicted probability that the step just taken terminated, `[batch]`.
    pub termination_prob: Tensor<1>,
}

/// The OC-STORM world model (or STORM, or objects only; see [`WorldModelConfig::modules`] and
/// [`WorldModelConfig::backbone`]).
#[derive(Module, Debug)]
pub struct WorldModel {
    object_vae: Option<ObjectVae>,
    visual_vae: Option<VisualVae>,
    object_stem: Option<TokenStem>,
    visual_stem: Option<TokenStem>,
    transformer: SpatialTemporalTransformer,
    object_prior: Option<ObjectPriorHead>,
    visual_prior: Option<VisualPriorHead>,
    // The spatial-temporal backbone's query-token heads, or STORM's decoders: one pair is
    // present. Separate fields rather than an enum keep the weights' names of checkpoints
    // written before STORM's backbone existed (`reward_head.*`).
    reward_head: Option<QueryHead>,
    termination_head: Option<QueryHead>,
    reward_decoder: Option<MlpDecoder>,
    termination_decoder: Option<MlpDecoder>,
    #[module(skip)]
    config: WorldModelConfig,
}

/// `[1, keys]`: the value of each key's bit, `2^i`.
fn key_powers(keys: usize, device: &Device) -> Tensor<2, Int> {
    let powers: Vec<i64> = (0..keys).map(|i| 1i64 << i).collect();
    Tensor::from_data(TensorData::new(powers, [1, keys]), device)
}

/// A reward or termination head over the hidden states of each step: the query-token head over
/// all of a step's tokens, or STORM's decoder of its one token.
///
/// # Shapes
/// - `hidden`: `[batch, time, slots, d_model]` (one slot with a decoder)
/// - output: `[batch, time, d_output]`
fn step_head(
    query: &Option<QueryHead>,
    decoder: &Option<MlpDecoder>,
    hidden: Tensor<4>,
) -> Tensor<3> {
    match (query, decoder) {
        (Some(head), _) => head.forward(hidden),
        (None, Some(decoder)) => {
            let [b, t, n, d] = hidden.dims();
            assert_eq!(n, 1, "STORM's decoders read one token per step, not {n}");
            decoder.forward(hidden.reshape([b, t, d]))
        }
        (None, None) => unreachable!("the model is built with one kind of step head"),
    }
}

impl WorldModelConfig {
    /// Builds the world model.
    ///
    /// # Panics
    /// If [`validate`](Self::validate) refuses the configuration.
    pub fn init(&self, device: &Device) -> WorldModel {
        if let Err(e) = self.validate() {
            panic!("{e}");
        }
        let objects = self.modules.has_objects();
        let visual = self.modules.has_visual();
        let query = self.backbone == Backbone::SpatialTemporal;
        let model = WorldModel {
            object_vae: objects.then(|| self.object_vae().init(device)),
            visual_vae: visual.then(|| self.visual_vae().init(device)),
            object_stem: objects.then(|| self.object_stem().init(device)),
            visual_stem: visual.then(|| self.visual_stem().init(device)),
            transformer: self.transformer().init(device),
            object_prior: objects.then(|| self.object_prior().init(device)),
            visual_prior: visual.then(|| self.visual_prior().init(device)),
            reward_head: query.then(|| self.query_head(self.reward_bins).init(device)),
            termination_head: query.then(|| self.query_head(1).init(device)),
            reward_decoder: (!query).then(|| self.mlp_decoder(self.reward_bins).init(device)),
            termination_decoder: (!query).then(|| self.mlp_decoder(1).init(device)),
            config: self.clone(),
        };
        // Ids that a rebuilt model shares, so a checkpoint's optimiser state finds its params.
        super::param_ids::stable_param_ids(model, "world_model")
    }
}

impl WorldModel {
    /// The configuration the model was built from.
    pub fn config(&self) -> &WorldModelConfig {
        &self.config
    }

    /// Checks that an observation has exactly the parts and sizes the model expects.
    pub fn check_observation(&self, obs: &Observation) -> Result<[usize; 2], ModelError> {
        let cfg = &self.config;
        let bad = |m: String| Err(ModelError::InvalidInput(m));
        let Some([b, t]) = obs.batch_time() else {
            return bad("the observation has neither objects nor frames".into());
        };
        match (&obs.objects, cfg.modules.has_objects()) {
            (Some(o), true) => {
                let want = [b, t, cfg.num_objects, cfg.obj_dim];
                if o.dims() != want {
                    return bad(format!("objects are {:?}, expected {want:?}", o.dims()));
                }
            }
            (None, true) => return bad("the object module is on but no objects were given".into()),
            (Some(_), false) => return bad("objects given but the object module is off".into()),
            (None, false) => {}
        }
        match (&obs.frames, cfg.modules.has_visual()) {
            (Some(f), true) => {
                let s = cfg.image_size;
                let want = [b, t, cfg.image_channels, s, s];
                if f.dims() != want {
                    return bad(format!("frames are {:?}, expected {want:?}", f.dims()));
                }
            }
            (None, true) => return bad("the visual module is on but no frames were given".into()),
            (Some(_), false) => return bad("frames given but the visual module is off".into()),
            (None, false) => {}
        }
        Ok([b, t])
    }

    /// Checks a training batch: observation parts, `[batch, time]` of actions, rewards and
    /// terminations, and at least two steps (the KL terms compare step t+1 with step t).
    pub fn check_batch(&self, batch: &WorldModelBatch) -> Result<(), ModelError> {
        let bt = self.check_observation(&batch.observation)?;
        for (name, dims) in [
            ("actions", batch.actions.dims()),
            ("rewards", batch.rewards.dims()),
            ("terminations", batch.terminations.dims()),
        ] {
            if dims != bt {
                return Err(ModelError::InvalidInput(format!(
                    "{name} are {dims:?}, expected {bt:?}"
                )));
            }
        }
        if bt[1] < 2 {
            return Err(ModelError::InvalidInput(
                "training sequences need at least 2 steps".into(),
            ));
        }
        Ok(())
    }

    /// Posterior distributions and straight-through samples of observed steps.
    ///
    /// # Shapes
    /// See [`Observation`] and [`Posterior`].
    ///
    /// # Panics
    /// If [`check_observation`](Self::check_observation) refuses `obs`.
    pub fn encode(&self, obs: &Observation) -> Posterior {
        let [b, t] = self
            .check_observation(obs)
            .unwrap_or_else(|e| panic!("{e}"));
        let objects = self
            .object_vae
            .as_ref()
            .zip(obs.objects.clone())
            .map(|(vae, o)| vae.encode(o));
        let visual = self
            .visual_vae
            .as_ref()
            .zip(obs.frames.clone())
            .map(|(vae, f)| vae.encode(f));
        let cfg = &self.config;
        let samples = Latents {
            objects: objects.clone().map(|p| {
                straight_through_sample(p).reshape([b, t, cfg.num_objects, cfg.obj_latent_dim()])
            }),
            visual: visual
                .clone()
                .map(|p| straight_through_sample(p).reshape([b, t, cfg.vis_latent_dim()])),
        };
        Posterior {
            objects,
            visual,
            samples,
        }
    }

    /// The model's input vector of each action: one-hot of an action index, or of a key
    /// bitmask (`multi_binary`: bit `i` is key `i`) per key a one-hot pair `[up, down]`
    /// ([`KeyEncoding::Pairs`], the reference's) or one 0/1 value ([`KeyEncoding::Bits`]).
    ///
    /// # Shapes
    /// - `actions`: `[batch, time]`
    /// - output: `[batch, time, config.action_inputs()]`
    pub fn action_vectors(&self, actions: Tensor<2, Int>) -> Tensor<3> {
        let [b, t] = actions.dims();
        let a = self.config.num_actions;
        if self.config.multi_binary {
            let powers = key_powers(a, &actions.device());
            let bits = (actions.reshape([b * t, 1]).expand([b * t, a]) / powers)
                .remainder_scalar(2)
                .float();
            match self.config.key_encoding {
                KeyEncoding::Bits => bits.reshape([b, t, a]),
                KeyEncoding::Pairs => {
                    let up = bits.clone().neg().add_scalar(1.0);
                    Tensor::stack::<3>(vec![up, bits], 2).reshape([b, t, 2 * a])
                }
            }
        } else {
            actions
                .reshape([b * t])
                .one_hot::<2>(a)
                .float()
                .reshape([b, t, a])
        }
    }

    /// Key bitmasks (what replay stores and [`action_vectors`](Self::action_vectors) reads) from
    /// 0/1 key states, bit `i` = key `i`.
    ///
    /// # Shapes
    /// - `keys`: `[n, num_keys]`
    /// - output: `[n]`
    pub fn key_bitmask(keys: Tensor<2, Int>) -> Tensor<1, Int> {
        let [n, k] = keys.dims();
        let powers = key_powers(k, &keys.device());
        (keys * powers).sum_dim(1).reshape([n])
    }

    /// Tokens of each step: every latent concatenated with the action vector of that step.
    ///
    /// # Shapes
    /// - `actions`: `[batch, time]`
    /// - output: `[batch, time, slots, d_model]`
    pub fn tokens(&self, latents: &Latents, actions: Tensor<2, Int>) -> Tensor<4> {
        let [b, t] = actions.dims();
        let a = self.config.action_inputs();
        let onehot = self.action_vectors(actions);
        let mut tokens = Vec::with_capacity(2);
        if let (Some(stem), Some(z)) = (&self.object_stem, &latents.objects) {
            let [zb, zt, k, _] = z.dims();
            assert_eq!(
                [zb, zt],
                [b, t],
                "object latents and actions differ in [batch, time]"
            );
            let action = onehot.clone().unsqueeze_dim::<4>(2).expand([b, t, k, a]);
            tokens.push(stem.forward(Tensor::cat(vec![z.clone(), action], 3)));
        }
        if let (Some(stem), Some(z)) = (&self.visual_stem, &latents.visual) {
            let [zb, zt, _] = z.dims();
            assert_eq!(
                [zb, zt],
                [b, t],
                "visual latent and actions differ in [batch, time]"
            );
            let token = stem.forward(Tensor::cat(vec![z.clone(), onehot], 2));
            tokens.push(token.unsqueeze_dim::<4>(2));
        }
        assert_eq!(
            tokens.len(),
            usize::from(self.object_stem.is_some()) + usize::from(self.visual_stem.is_some()),
            "latents are missing a part of the configured modules"
        );
        Tensor::cat(tokens, 2)
    }

    /// Runs the transformer over `time` new steps after those held in `cache` (an empty cache
    /// for whole sequences) and returns their hidden states.
    ///
    /// # Shapes
    /// - `actions`: `[batch, time]`
    /// - output: `[batch, time, slots, d_model]`
    pub fn observe(
        &self,
        latents: &Latents,
        actions: Tensor<2, Int>,
        cache: &mut KvCache,
    ) -> Tensor<4> {
        self.transformer
            .forward_cached(self.tokens(latents, actions), cache)
    }

    /// An empty cache for this model, with room for `max_seq_len` steps.
    pub fn empty_cache(&self) -> KvCache {
        KvCache::new(self.transformer.num_layers())
    }

    /// An empty cache with room for `steps` steps (see [`KvCache::with_capacity`]).
    pub fn cache_with_capacity(&self, steps: usize) -> KvCache {
        KvCache::with_capacity(self.transformer.num_layers(), steps)
    }

    /// A cache for one pass over whole sequences (see [`KvCache::single_pass`]).
    pub fn single_pass_cache(&self) -> KvCache {
        KvCache::single_pass(self.transformer.num_layers())
    }

    /// Object and visual parts of hidden states.
    ///
    /// # Shapes
    /// - `hidden`: `[batch, time, slots, d_model]`
    /// - output: `[batch, time, objects, d_model]` and `[batch, time, d_model]`
    pub fn split_hidden(&self, hidden: Tensor<4>) -> (Option<Tensor<4>>, Option<Tensor<3>>) {
        let [b, t, n, d] = hidden.dims();
        let k = self.config.object_tokens();
        let objects = (k > 0).then(|| hidden.clone().slice([0..b, 0..t, 0..k, 0..d]));
        let visual = self
            .config
            .modules
            .has_visual()
            .then(|| hidden.slice([0..b, 0..t, k..n, 0..d]).reshape([b, t, d]));
        (objects, visual)
    }

    /// Priors over the next step's latents.
    ///
    /// # Shapes
    /// - `hidden`: `[batch, time, slots, d_model]`
    pub fn priors(&self, hidden: Tensor<4>) -> Priors {
        let (h_obj, h_vis) = self.split_hidden(hidden);
        Priors {
            objects: self
                .object_prior
                .as_ref()
                .zip(h_obj)
                .map(|(head, h)| head.forward(h)),
            visual: self
                .visual_prior
                .as_ref()
                .zip(h_vis)
                .map(|(head, h)| head.forward(h)),
        }
    }

    /// Straight-through samples of prior distributions, flattened per token.
    pub fn sample(&self, priors: &Priors) -> Latents {
        let cfg = &self.config;
        Latents {
            objects: priors.objects.clone().map(|p| {
                let [b, t, k, _, _] = p.dims();
                straight_through_sample(p).reshape([b, t, k, cfg.obj_latent_dim()])
            }),
            visual: priors.visual.clone().map(|p| {
                let [b, t, _, _] = p.dims();
                straight_through_sample(p).reshape([b, t, cfg.vis_latent_dim()])
            }),
        }
    }

    /// Two-hot reward logits of each step.
    ///
    /// # Shapes
    /// - `hidden`: `[batch, time, slots, d_model]`
    /// - output: `[batch, time, reward_bins]`
    pub fn reward_logits(&self, hidden: Tensor<4>) -> Tensor<3> {
        step_head(&self.reward_head, &self.reward_decoder, hidden)
    }

    /// Termination logit of each step.
    ///
    /// # Shapes
    /// - `hidden`: `[batch, time, slots, d_model]`
    /// - output: `[batch, time]`
    pub fn termination_logits(&self, hidden: Tensor<4>) -> Tensor<2> {
        let [b, t, _, _] = hidden.dims();
        step_head(&self.termination_head, &self.termination_decoder, hidden).reshape([b, t])
    }

    /// Actor-critic features: object latents, object hidden states, visual latent, visual hidden
    /// state, concatenated in that order.
    ///
    /// # Shapes
    /// - `hidden`: `[batch, time, slots, d_model]`
    /// - output: `[batch, time, feature_dim]`
    pub fn features(&self, latents: &Latents, hidden: Tensor<4>) -> Tensor<3> {
        let [b, t, _, _] = hidden.dims();
        let (h_obj, h_vis) = self.split_hidden(hidden);
        let mut parts: Vec<Tensor<3>> = Vec::with_capacity(4);
        if let (Some(z), Some(h)) = (&latents.objects, h_obj) {
            parts.push(z.clone().reshape([b as i32, t as i32, -1]));
            parts.push(h.reshape([b as i32, t as i32, -1]));
        }
        if let (Some(z), Some(h)) = (&latents.visual, h_vis) {
            parts.push(z.clone());
            parts.push(h);
        }
        let features = Tensor::cat(parts, 2);
        assert_eq!(
            features.dims()[2],
            self.config.feature_dim(),
            "feature size mismatch"
        );
        features
    }

    /// The training forward pass over whole sequences.
    ///
    /// # Panics
    /// If [`check_batch`](Self::check_batch) refuses the batch.
    pub fn forward(&self, batch: &WorldModelBatch) -> WorldModelOutput {
        self.check_batch(batch).unwrap_or_else(|e| panic!("{e}"));
        let posterior = self.encode(&batch.observation);
        let reconstructed_objects = self
            .object_vae
            .as_ref()
            .zip(posterior.samples.objects.clone())
            .map(|(vae, z)| vae.decode(z));
        let reconstructed_frames = self
            .visual_vae
            .as_ref()
            .zip(posterior.samples.visual.clone())
            .map(|(vae, z)| vae.decode(z));
        let mut cache = self.single_pass_cache();
        let hidden = self.observe(&posterior.samples, batch.actions.clone(), &mut cache);
        WorldModelOutput {
            priors: self.priors(hidden.clone()),
            reward_logits: self.reward_logits(hidden.clone()),
            termination_logits: self.termination_logits(hidden.clone()),
            hidden,
            posterior,
            reconstructed_objects,
            reconstructed_frames,
        }
    }

    /// The loss terms of a batch.
    pub fn loss(&self, batch: &WorldModelBatch) -> WorldModelLosses {
        let output = self.forward(batch);
        self.losses(batch, &output)
    }

    /// The loss terms of a batch from its forward pass.
    pub fn losses(&self, batch: &WorldModelBatch, out: &WorldModelOutput) -> WorldModelLosses {
        let cfg = &self.config;
        let w = cfg.loss_weights;
        let device = batch.rewards.device();
        let zero = || Tensor::<1>::zeros([1], &device);
        let [b, t] = batch.rewards.dims();

        let reconstruction_objects = match (&out.reconstructed_objects, &batch.observation.objects)
        {
            (Some(rec), Some(obj)) => (rec.clone() - obj.clone())
                .square()
                .sum_dim(3)
                .mean()
                .reshape([1]),
            _ => zero(),
        };
        let reconstruction_visual = match (&out.reconstructed_frames, &batch.observation.frames) {
            (Some(rec), Some(frames)) => (rec.clone() - frames.clone())
                .square()
                .reshape([b as i32 * t as i32, -1])
                .sum_dim(1)
                .mean()
                .reshape([1]),
            _ => zero(),
        };
        let reward = cfg.two_hot().loss(
            out.reward_logits.clone().reshape([b * t, cfg.reward_bins]),
            batch.rewards.clone().reshape([b * t]),
        );
        let termination = binary_cross_entropy_with_logits(
            out.termination_logits.clone().reshape([b * t]),
            batch.terminations.clone().reshape([b * t]),
        );

        // The prior read at step t predicts the posterior of step t+1.
        let (dynamics_objects, representation_objects, kl_objects) =
            match (&out.posterior.objects, &out.priors.objects) {
                (Some(post), Some(prior)) => {
                    let [_, _, k, c, n] = post.dims();
                    let post = post.clone().slice([0..b, 1..t, 0..k, 0..c, 0..n]);
                    let prior = prior.clone().slice([0..b, 0..t - 1, 0..k, 0..c, 0..n]);
                    let (dynamics, raw) =
                        object_kl_loss(post.clone().detach(), prior.clone(), cfg.free_bits);
                    let (representation, _) = object_kl_loss(post, prior.detach(), cfg.free_bits);
                    (dynamics, representation, raw)
                }
                _ => (zero(), zero(), zero()),
            };
        let (dynamics_visual, representation_visual, kl_visual) =
            match (&out.posterior.visual, &out.priors.visual) {
                (Some(post), Some(prior)) => {
                    let [_, _, c, n] = post.dims();
                    let post = post.clone().slice([0..b, 1..t, 0..c, 0..n]);
                    let prior = prior.clone().slice([0..b, 0..t - 1, 0..c, 0..n]);
                    let (dynamics, raw) =
                        visual_kl_loss(post.clone().detach(), prior.clone(), cfg.free_bits);
                    let (representation, _) = visual_kl_loss(post, prior.detach(), cfg.free_bits);
                    (dynamics, representation, raw)
                }
                _ => (zero(), zero(), zero()),
            };

        let total = reconstruction_objects
            .clone()
            .mul_scalar(w.reconstruction_objects)
            + reconstruction_visual
                .clone()
                .mul_scalar(w.reconstruction_visual)
            + reward.clone().mul_scalar(w.reward)
            + termination.clone().mul_scalar(w.termination)
            + (dynamics_objects.clone() + dynamics_visual.clone()).mul_scalar(w.dynamics)
            + (representation_objects.clone() + representation_visual.clone())
                .mul_scalar(w.representation);
        WorldModelLosses {
            total,
            reconstruction_objects,
            reconstruction_visual,
            reward,
            termination,
            dynamics_objects,
            dynamics_visual,
            representation_objects,
            representation_visual,
            kl_objects,
            kl_visual,
        }
    }

    /// Starts imagination from real context steps: their posterior samples and actions fill the
    /// cache in one causal pass, and the prior of the last step gives the first imagined latents.
    /// The cache has room for `horizon` imagined steps after the context.
    ///
    /// # Shapes
    /// - `context`: `[batch, context, ...]`
    /// - `actions`: `[batch, context]`
    pub fn start_imagination(
        &self,
        context: &Observation,
        actions: Tensor<2, Int>,
        horizon: usize,
    ) -> ImaginationState {
        let posterior = self.encode(context);
        self.start_imagination_from_latents(&posterior.samples, actions, horizon)
    }

    /// [`start_imagination`](Self::start_imagination) from given context latents.
    ///
    /// # Shapes
    /// - `actions`: `[batch, context]`
    pub fn start_imagination_from_latents(
        &self,
        latents: &Latents,
        actions: Tensor<2, Int>,
        horizon: usize,
    ) -> ImaginationState {
        let [b, t] = actions.dims();
        assert!(t > 0, "imagination needs at least one context step");
        let mut cache = self.cache_with_capacity(t + horizon);
        let hidden = self.observe(latents, actions, &mut cache);
        let [_, _, n, d] = hidden.dims();
        let last = hidden.slice([0..b, t - 1..t, 0..n, 0..d]);
        let latents = self.sample(&self.priors(last.clone()));
        ImaginationState {
            cache,
            latents,
            hidden: last,
        }
    }

    /// One imagined step (run it on `model.valid()`, where dropout is off and no graph is
    /// recorded): the current latents with `actions` go through the transformer (only
    /// this step's tokens are projected; earlier steps come from the cache), reward and
    /// termination are read from the new hidden state, and the next latents are sampled from its
    /// prior. `state` moves to the next step.
    ///
    /// # Shapes
    /// - `actions`: `[batch]`
    pub fn imagine_step(
        &self,
        state: &mut ImaginationState,
        actions: Tensor<1, Int>,
    ) -> ImaginedStep {
        let [b] = actions.dims();
        let hidden = self.observe(&state.latents, actions.reshape([b, 1]), &mut state.cache);
        let reward_logits = self.reward_logits(hidden.clone());
        let reward = self
            .config
            .two_hot()
            .decode(reward_logits.reshape([b, self.config.reward_bins]));
        let termination_prob = sigmoid(self.termination_logits(hidden.clone()).reshape([b]));
        let latents = self.sample(&self.priors(hidden.clone()));
        state.latents = latents.clone();
        state.hidden = hidden.clone();
        ImaginedStep {
            latents,
            hidden,
            reward,
            termination_prob,
        }
    }
}

impl ImaginationState {
    /// Steps held in the cache.
    pub fn len(&self) -> usize {
        self.cache.len()
    }

    /// Whether the cache is empty (never true after `start_imagination`).
    pub fn is_empty(&self) -> bool {
        self.cache.is_empty()
    }
}

impl WorldModel {
    /// Actor-critic features of an imagination state: its current latents with the hidden state
    /// of the step before.
    ///
    /// # Shapes
    /// - output: `[batch, feature_dim]`
    pub fn state_features(&self, state: &ImaginationState) -> Tensor<2> {
        let f = self.features(&state.latents, state.hidden.clone());
        let [b, _, n] = f.dims();
        f.reshape([b, n])
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::model::config::ModuleSelection;
    use crate::model::latent::mode_one_hot;
    use burn::module::{ModuleVisitor, Param};
    use burn::optim::GradientsParams;
    use burn::tensor::{Distribution, TensorData};

    /// A model small enough for unit tests, with every part of the paper's structure and the
    /// reference's backbone for `modules`.
    pub(crate) fn tiny_config(modules: ModuleSelection) -> WorldModelConfig {
        WorldModelConfig {
            modules,
            backbone: Backbone::reference_for(modules),
            num_objects: 2,
            obj_dim: 6,
            num_actions: 3,
            object_hidden: 16,
            object_embed: 8,
            object_categoricals: 4,
            object_classes: 4,
            image_size: 16,
            image_channels: 3,
            visual_channels: 4,
            vis_final_width: 4,
            visual_categoricals: 4,
            visual_classes: 5,
            d_model: 16,
            num_layers: 2,
            num_heads: 2,
            ffn_hidden: 32,
            dropout: 0.1,
            max_seq_len: 8,
            reward_bins: 15,
            ..WorldModelConfig::default()
        }
    }

    pub(crate) fn random_batch(
        cfg: &WorldModelConfig,
        b: usize,
        t: usize,
        device: &Device,
    ) -> WorldModelBatch {
        let objects = cfg.modules.has_objects().then(|| {
            Tensor::<4>::random(
                [b, t, cfg.num_objects, cfg.obj_dim],
                Distribution::Normal(0.0, 1.0),
                device,
            )
        });
        let s = cfg.image_size;
        let frames = cfg.modules.has_visual().then(|| {
            Tensor::<5>::random(
                [b, t, cfg.image_channels, s, s],
                Distribution::Uniform(0.0, 1.0),
                device,
            )
        });
        let actions: Vec<i64> = (0..b * t).map(|i| (i % cfg.num_actions) as i64).collect();
        let terms: Vec<f32> = (0..b * t)
            .map(|i| if i % 5 == 4 { 1.0 } else { 0.0 })
            .collect();
        WorldModelBatch {
            observation: Observation { objects, frames },
            actions: Tensor::from_data(TensorData::new(actions, [b, t]), device),
            rewards: Tensor::random([b, t], Distribution::Normal(0.0, 2.0), device),
            terminations: Tensor::from_data(TensorData::new(terms, [b, t]), device),
        }
    }

    pub(crate) fn max_abs_diff<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> f32 {
        (a - b).abs().max().into_scalar::<f32>()
    }

    #[test]
    fn output_shapes_for_the_three_configurations() {
        let device = Device::flex();
        for modules in [
            ModuleSelection::Objects,
            ModuleSelection::Visual,
            ModuleSelection::Both,
        ] {
            let cfg = tiny_config(modules);
            let model = cfg.init(&device);
            let (b, t) = (2, 5);
            let batch = random_batch(&cfg, b, t, &device);
            let out = model.forward(&batch);
            let n = cfg.tokens_per_step();
            assert_eq!(out.hidden.dims(), [b, t, n, cfg.d_model], "{modules:?}");
            assert_eq!(out.reward_logits.dims(), [b, t, cfg.reward_bins]);
            assert_eq!(out.termination_logits.dims(), [b, t]);
            assert_eq!(
                out.priors.objects.as_ref().map(|p| p.dims()),
                modules.has_objects().then_some([b, t, 2, 4, 4])
            );
            assert_eq!(
                out.priors.visual.as_ref().map(|p| p.dims()),
                modules.has_visual().then_some([b, t, 4, 5])
            );
            assert_eq!(
                out.reconstructed_objects.as_ref().map(|r| r.dims()),
                modules.has_objects().then_some([b, t, 2, 6])
            );
            assert_eq!(
                out.reconstructed_frames.as_ref().map(|r| r.dims()),
                modules.has_visual().then_some([b, t, 3, 16, 16])
            );
            let features = model.features(&out.posterior.samples, out.hidden.clone());
            assert_eq!(features.dims(), [b, t, cfg.feature_dim()]);

            let losses = model.losses(&batch, &out).to_scalars();
            assert_eq!(losses.len(), WorldModelLosses::NAMES.len());
            for (name, v) in &losses {
                assert!(v.is_finite(), "{name} = {v}");
            }
            let get = |n: &str| losses.iter().find(|(k, _)| *k == n).unwrap().1;
            assert_eq!(
                get("world_model/reconstruction_objects_loss") > 0.0,
                modules.has_objects()
            );
            assert_eq!(
                get("world_model/reconstruction_visual_loss") > 0.0,
                modules.has_visual()
            );
            // Free bits: the clipped KL terms are at least 1 where a module is on.
            assert_eq!(
                get("world_model/dynamics_objects_loss") >= 1.0,
                modules.has_objects()
            );
            assert_eq!(
                get("world_model/dynamics_visual_loss") >= 1.0,
                modules.has_visual()
            );

            // Imagination shapes.
            let context = Observation {
                objects: batch
                    .observation
                    .objects
                    .clone()
                    .map(|o| o.slice([0..b, 0..3])),
                frames: batch
                    .observation
                    .frames
                    .clone()
                    .map(|f| f.slice([0..b, 0..3])),
            };
            let mut state =
                model.start_imagination(&context, batch.actions.clone().slice([0..b, 0..3]), 1);
            assert_eq!(model.state_features(&state).dims(), [b, cfg.feature_dim()]);
            let step = model.imagine_step(
                &mut state,
                Tensor::from_data(TensorData::new(vec![0i64, 2], [2]), &device),
            );
            assert_eq!(step.reward.dims(), [b]);
            assert_eq!(step.termination_prob.dims(), [b]);
            assert_eq!(step.hidden.dims(), [b, 1, n, cfg.d_model]);
            assert_eq!(state.len(), 4);
        }
    }

    #[test]
    fn inputs_that_do_not_fit_the_modules_are_refused() {
        let device = Device::flex();
        let model = tiny_config(ModuleSelection::Visual).init(&device);
        let both = random_batch(&tiny_config(ModuleSelection::Both), 2, 3, &device);
        let err = model.check_batch(&both).unwrap_err();
        assert!(err.to_string().contains("object module is off"), "{err}");

        let model = tiny_config(ModuleSelection::Both).init(&device);
        let mut short = random_batch(&tiny_config(ModuleSelection::Both), 2, 1, &device);
        assert!(
            model.check_batch(&short).is_err(),
            "one step gives no KL target"
        );
        short.observation.frames = None;
        assert!(model.check_observation(&short.observation).is_err());
        let mut wrong_k = random_batch(&tiny_config(ModuleSelection::Both), 2, 3, &device);
        wrong_k.observation.objects = Some(Tensor::zeros([2, 3, 5, 6], &device));
        let err = model.check_batch(&wrong_k).unwrap_err();
        assert!(
            err.to_string().contains("objects are [2, 3, 5, 6]"),
            "{err}"
        );
        model
            .check_batch(&random_batch(model.config(), 2, 3, &device))
            .unwrap();
    }

    #[test]
    fn imagination_through_the_cache_matches_a_full_causal_pass() {
        imagination_matches_a_full_pass(tiny_config(ModuleSelection::Both));
    }

    #[test]
    fn storms_imagination_through_the_cache_matches_a_full_causal_pass() {
        imagination_matches_a_full_pass(tiny_config(ModuleSelection::Visual));
    }

    fn imagination_matches_a_full_pass(cfg: WorldModelConfig) {
        // Inference device: no dropout, and sampling draws from the device's generator.
        let device = Device::flex();
        device.seed(11);
        let model = cfg.init(&device);
        let (b, context, horizon) = (3, 3, 4);
        let batch = random_batch(&cfg, b, context, &device);
        let posterior = model.encode(&batch.observation);
        let context_latents = Latents {
            objects: posterior
                .objects
                .map(|p| mode_one_hot(p).reshape([b, context, 2, 16])),
            visual: posterior
                .visual
                .map(|p| mode_one_hot(p).reshape([b, context, 20])),
        };
        let mut state =
            model.start_imagination_from_latents(&context_latents, batch.actions.clone(), horizon);

        let mut latents = vec![context_latents];
        let mut actions = vec![batch.actions.clone()];
        let mut hidden = Vec::new();
        let mut priors_obj = Vec::new();
        let mut priors_vis = Vec::new();
        let mut rewards = Vec::new();
        for i in 0..horizon {
            let a: Vec<i64> = (0..b).map(|j| ((i + j) % cfg.num_actions) as i64).collect();
            let a = Tensor::<1, Int>::from_data(TensorData::new(a, [b]), &device);
            latents.push(state.latents.clone());
            actions.push(a.clone().reshape([b, 1]));
            let step = model.imagine_step(&mut state, a);
            let p = model.priors(step.hidden.clone());
            priors_obj.extend(p.objects);
            priors_vis.extend(p.visual);
            rewards.push(step.reward);
            hidden.push(step.hidden);
        }
        assert_eq!(state.len(), context + horizon);

        let all_latents = Latents::cat_time(latents);
        let all_actions = Tensor::cat(actions, 1);
        let full = model.observe(&all_latents, all_actions, &mut model.empty_cache());
        let [_, t, n, d] = full.dims();
        assert_eq!(t, context + horizon);
        let full_tail = full.slice([0..b, context..t, 0..n, 0..d]);
        let diff = max_abs_diff(full_tail.clone(), Tensor::cat(hidden, 1));
        assert!(diff < 1e-4, "hidden states differ by {diff}");
        let priors = model.priors(full_tail.clone());
        let diff_obj = priors
            .objects
            .map_or(0.0, |p| max_abs_diff(p, Tensor::cat(priors_obj, 1)));
        let diff_vis = priors
            .visual
            .map_or(0.0, |p| max_abs_diff(p, Tensor::cat(priors_vis, 1)));
        assert!(
            diff_obj < 1e-4 && diff_vis < 1e-4,
            "prior log-probs differ by {diff_obj} / {diff_vis}"
        );
        let rewards_full = cfg
            .two_hot()
            .decode(
                model
                    .reward_logits(full_tail)
                    .reshape([b * horizon, cfg.reward_bins]),
            )
            .reshape([b, horizon]);
        let rewards_steps = Tensor::stack::<2>(rewards, 1);
        let diff = max_abs_diff(rewards_full, rewards_steps);
        assert!(diff < 1e-3, "imagined rewards differ by {diff}");
    }

    /// Collects the parameters that got no gradient or an all-zero one.
    struct GradCheck<'a> {
        grads: &'a GradientsParams,
        path: Vec<String>,
        missing: Vec<String>,
        checked: usize,
    }

    impl ModuleVisitor for GradCheck<'_> {
        fn enter_module(&mut self, name: &str, _container_type: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _name: &str, _container_type: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            // Batch-norm running statistics are module state, not trainable parameters.
            if !param.val().is_require_grad() {
                return;
            }
            self.checked += 1;
            let nonzero = self
                .grads
                .get::<D>(param.id)
                .map(|g| g.abs().sum().into_scalar::<f32>() > 0.0)
                .unwrap_or(false);
            if !nonzero {
                self.missing.push(self.path.join("."));
            }
        }
    }

    #[test]
    fn every_parameter_gets_a_gradient_from_the_total_loss() {
        every_parameter_gets_a_gradient(tiny_config(ModuleSelection::Both), 50);
    }

    #[test]
    fn every_parameter_of_storm_gets_a_gradient() {
        every_parameter_gets_a_gradient(tiny_config(ModuleSelection::Visual), 30);
    }

    /// The paths of every float parameter of a module.
    struct ParamPaths {
        path: Vec<String>,
        all: Vec<String>,
    }

    impl ModuleVisitor for ParamPaths {
        fn enter_module(&mut self, name: &str, _container_type: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _name: &str, _container_type: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, _param: &Param<Tensor<D>>) {
            self.all.push(self.path.join("."));
        }
    }

    fn param_paths(model: &WorldModel) -> Vec<String> {
        let mut paths = ParamPaths {
            path: Vec::new(),
            all: Vec::new(),
        };
        model.visit(&mut paths);
        paths.all
    }

    /// Visual only builds STORM by default (no spatial blocks, decoders for reward and
    /// termination, the reference's `agents/visual`), and the one-token spatial-temporal model
    /// on request, with the weights' names of the checkpoints written before the choice.
    #[test]
    fn visual_only_builds_storm_or_the_spatial_temporal_model() {
        let device = Device::flex();
        let storm = param_paths(&tiny_config(ModuleSelection::Visual).init(&device));
        let has = |paths: &[String], part: &str| paths.iter().any(|p| p.contains(part));
        for absent in ["spatial", "reward_head", "termination_head"] {
            assert!(!has(&storm, absent), "STORM has {absent}");
        }
        assert!(has(&storm, "reward_decoder.body.layers.1.norm"));
        assert!(has(&storm, "termination_decoder.out"));
        assert!(has(&storm, "transformer.layers.1.temporal"));

        let cfg = WorldModelConfig {
            backbone: Backbone::SpatialTemporal,
            ..tiny_config(ModuleSelection::Visual)
        };
        let one_token = param_paths(&cfg.init(&device));
        for present in [
            "transformer.spatial_embedding",
            "transformer.layers.0.spatial.qkv",
            "reward_head.query",
            "termination_head.block",
        ] {
            assert!(has(&one_token, present), "no {present}");
        }
        assert!(!has(&one_token, "reward_decoder") && !has(&one_token, "termination_decoder"));
    }

    fn every_parameter_gets_a_gradient(cfg: WorldModelConfig, at_least: usize) {
        let device = Device::flex().autodiff();
        device.seed(5);
        // Without free bits the KL terms always reach the prior heads; with them a KL below the
        // floor (likely at initialisation) carries no gradient by design.
        let cfg = WorldModelConfig {
            free_bits: 0.0,
            ..cfg
        };
        let model = cfg.init(&device);
        // max_seq_len = time, so every temporal embedding row is used.
        let batch = random_batch(&cfg, 2, cfg.max_seq_len, &device);
        let loss = model.loss(&batch);
        let grads = GradientsParams::from_grads(loss.total.backward(), &model);
        let mut check = GradCheck {
            grads: &grads,
            path: Vec::new(),
            missing: Vec::new(),
            checked: 0,
        };
        model.visit(&mut check);
        assert!(
            check.checked > at_least,
            "only {} parameters visited",
            check.checked
        );
        assert!(
            check.missing.is_empty(),
            "no gradient for {:?}",
            check.missing
        );
    }

    #[test]
    fn multi_binary_actions_become_key_vectors() {
        let device = Device::flex();
        let cfg = WorldModelConfig {
            num_actions: 3,
            multi_binary: true,
            key_encoding: KeyEncoding::Bits,
            ..tiny_config(ModuleSelection::Visual)
        };
        let wm = cfg.init(&device);
        // Masks 0, 1 (key 0), 6 (keys 1 and 2), 7 (all).
        let codes =
            || Tensor::<2, Int>::from_data(TensorData::new(vec![0i64, 1, 6, 7], [2, 2]), &device);
        let v: Vec<f32> = wm
            .action_vectors(codes())
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert_eq!(v, [0., 0., 0., 1., 0., 0., 0., 1., 1., 1., 1., 1.]);
        // The reference's: per key a one-hot pair, [up, down].
        let pairs = WorldModelConfig {
            key_encoding: KeyEncoding::Pairs,
            ..cfg.clone()
        };
        assert_eq!(pairs.action_inputs(), 6);
        let v: Vec<f32> = pairs
            .init(&device)
            .action_vectors(codes())
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        #[rustfmt::skip]
        assert_eq!(v, [
            1., 0., 1., 0., 1., 0.,
            0., 1., 1., 0., 1., 0.,
            1., 0., 0., 1., 0., 1.,
            0., 1., 0., 1., 0., 1.,
        ]);
        // Without multi_binary the same codes are indices, one-hot.
        let cfg = WorldModelConfig {
            multi_binary: false,
            num_actions: 8,
            ..cfg
        };
        let wm = cfg.init(&device);
        let a = Tensor::<2, Int>::from_data(TensorData::new(vec![6i64], [1, 1]), &device);
        let v: Vec<f32> = wm
            .action_vectors(a)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert_eq!(v, [0., 0., 0., 0., 0., 0., 1., 0.]);
    }
}
