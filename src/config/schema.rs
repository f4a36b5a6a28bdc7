//! The TOML schema: one struct per section, every field defaulting to the paper's value
//! (`docs/method.md`). These are the user-facing settings; model and training code
//! convert them into their own config types (`train::settings`).
//!
//! Where a setting is a field of [`WorldModelConfig`] or [`AgentConfig`], its default is read
//! from there, so each of the paper's numbers is written once, in the layer that uses it;
//! `train::settings` has a test that a default config describes exactly the paper's model
//! and agent. Settings with no model-side counterpart (schedule, replay, environment) are
//! written here.
//!
//! Every struct uses `#[serde(default)]`, so a config file names only what differs from the
//! paper, and `deny_unknown_fields`, so a misspelt key is an error instead of a silent default.

use serde::{Deserialize, Serialize};
use std::path::PathBuf;

use crate::agent::AgentConfig;
use crate::agent::policy::PolicyKind;
use crate::model::WorldModelConfig;

/// An `f32` paper value as the `f64` the TOML holds: the decimal it was written as (0.985),
/// not the nearest `f64` to the `f32` (0.98500001430511474609375), so a default config reads
/// and saves the paper's numbers.
fn widen(x: f32) -> f64 {
    x.to_string().parse().expect("an f32 prints as a decimal")
}

/// A whole run: environment, objects, world model, agent, training, evaluation and logging.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    pub env: EnvSection,
    pub objects: ObjectsSection,
    pub world_model: WorldModelSection,
    pub agent: AgentSection,
    pub train: TrainSection,
    pub eval: EvalSection,
    pub logging: LoggingSection,
}

/// Which environment adapter runs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EnvKind {
    /// The Arcade Learning Environment, Atari 100k protocol (docs/method.md section 1).
    #[default]
    Atari,
    /// The built-in toy game: catch a small falling ball over a moving background.
    Catch,
    /// Hollow Knight boss fights (docs/method.md section 7), played over TCP through the game-side
    /// bridge (`docs/hollow-knight-protocol.md`).
    HollowKnight,
    /// Any game behind a game server (`python/octorm_env` for Gymnasium environments), over
    /// TCP with the game protocol (`docs/game-protocol.md`).
    Remote,
}

/// `[env]`: the environment and its protocol.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnvSection {
    pub kind: EnvKind,
    /// ROM name for Atari, as in the `rom` column of `atari100k.csv` (`pong`, `ms_pacman`, ...).
    pub game: String,
    /// Sticky actions: 0 for the OC-STORM ("NoFrameskip-v4") protocol, 0.25 for "v5" (STORM).
    pub repeat_action_probability: f64,
    /// Raw emulator frames per agent step.
    pub frame_skip: u32,
    /// Upper bound of the uniform 1..=noop_max random no-op frames after each reset (0 = none).
    pub noop_max: u32,
    /// Time limit in raw frames; reaching it truncates (never terminates) the episode.
    pub max_episode_frames: u64,
    /// Use ALE's 18 legal actions instead of the game's minimal action set.
    pub full_action_space: bool,
    /// Side of the square frame the visual module sees (area-filtered from the raw frame).
    pub image_size: u32,
    /// `kind = "hollow_knight"`: the game bridge's `host:port` (it runs on the game machine).
    pub address: String,
    /// `kind = "hollow_knight"`: the bridge's shared token (none: an empty token). Saved in the
    /// run's `config.toml` like every setting; `token_file` keeps it out of the run directory.
    pub token: Option<String>,
    /// `kind = "hollow_knight"`: a file holding the token (surrounding whitespace ignored);
    /// not together with `token`.
    pub token_file: Option<PathBuf>,
    /// `kind = "hollow_knight"`: the boss (`Mawlek`, `Hornet Protector`, `Pure Vessel`, ...; case
    /// and spaces do not matter); empty: the one the bridge announces. It picks the enemies
    /// whose damage counts fully.
    pub boss: String,
    /// `kind = "hollow_knight"`: enemy names whose damage counts fully; empty: the reference's
    /// list for `boss`.
    pub major_enemies: Vec<String>,
    /// `kind = "hollow_knight"`: damage dealt is divided by this (the reference: 32, its nail
    /// damage, so a nail hit on the boss is worth about 1).
    pub nail_damage: f64,
    /// `kind = "hollow_knight"`: weight of damage dealt to enemies other than the boss (0.3).
    pub minor_enemy_weight: f64,
    /// `kind = "hollow_knight"`: reward per mask healed (the reference: 2).
    pub heal_reward: f64,
    /// `kind = "hollow_knight"`: the scene a fight returns to when it ends (the Hall of Gods).
    pub hub_scene: String,
    /// `kind = "hollow_knight"`: seconds to connect and finish the handshake, per attempt.
    pub connect_timeout_secs: f64,
    /// `kind = "hollow_knight"`: seconds a step may take before the connection counts as
    /// dropped (a step is 1/9 s at the paper's rate).
    pub step_timeout_secs: f64,
    /// `kind = "hollow_knight"`: seconds a reset may take (walking into the fight).
    pub reset_timeout_secs: f64,
    /// `kind = "hollow_knight"`: retries after a failed connect or reset before giving up.
    pub reconnect_attempts: u32,
    /// `kind = "hollow_knight"`: seconds before the first retry, doubled after each (at most
    /// 30 s).
    pub reconnect_backoff_secs: f64,
    /// `kind = "hollow_knight"`: stop retrying after this many seconds in all.
    pub reconnect_max_secs: f64,
    /// Settings of the toy game, used when `kind = "catch"`.
    pub catch: CatchSection,
    /// `kind = "remote"`: what the game server must declare.
    pub remote: RemoteSection,
}

impl Default for EnvSection {
    fn default() -> Self {
        Self {
            kind: EnvKind::Atari,
            game: "pong".into(),
            repeat_action_probability: 0.0,
            frame_skip: 4,
            noop_max: 30,
            max_episode_frames: 108_000,
            full_action_space: false,
            image_size: WorldModelConfig::default().image_size as u32,
            address: "127.0.0.1:7799".into(),
            token: None,
            token_file: None,
            boss: String::new(),
            major_enemies: Vec::new(),
            nail_damage: 32.0,
            minor_enemy_weight: 0.3,
            heal_reward: 2.0,
            hub_scene: "GG_Workshop".into(),
            connect_timeout_secs: 5.0,
            step_timeout_secs: 10.0,
            reset_timeout_secs: 60.0,
            reconnect_attempts: 10,
            reconnect_backoff_secs: 0.5,
            reconnect_max_secs: 120.0,
            catch: CatchSection::default(),
            remote: RemoteSection::default(),
        }
    }
}

/// `[env.remote]`: what a game server's Welcome must declare (`env.kind = "remote"`); a
/// setting left out accepts whatever the server declares. The connection itself is
/// `env.address`, `env.token` and the timeouts, as for Hollow Knight.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RemoteSection {
    /// `"discrete"`, `"multi_binary"` or `"multi_discrete"`.
    pub action_space: Option<String>,
    /// Actions (discrete), keys (multi-binary) or combinations (multi-discrete).
    pub actions: Option<u64>,
    /// Frame size in pixels.
    pub width: Option<u32>,
    pub height: Option<u32>,
}

/// `[env.catch]`: the toy game. A ball a few pixels wide falls from the top; the paddle at the
/// bottom catches it (+1) or misses it (-1); the background scrolls and changes colour, so
/// reconstructing pixels rewards modelling the background, not the ball.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CatchSection {
    /// Side of the square native frame, in pixels.
    pub size: u32,
    /// Side of the square ball (2 pixels after the 64x64 resize at the defaults).
    pub ball_size: u32,
    pub paddle_width: u32,
    pub paddle_height: u32,
    /// Pixels the paddle moves per LEFT/RIGHT step.
    pub paddle_speed: u32,
    /// Pixels the ball falls per step.
    pub fall_speed: u32,
    /// Largest horizontal ball speed (pixels per step, drawn per ball; walls bounce).
    pub max_drift: u32,
    /// Balls per episode; the episode terminates after the last one lands.
    pub balls: u32,
    /// Draw the moving striped background (off: plain black).
    pub background: bool,
    /// Two held keys, LEFT and RIGHT (`MultiBinary(2)`; both or neither stay), instead of three
    /// discrete actions: the toy check of multi-binary actions (Hollow Knight's kind).
    pub keys: bool,
}

impl Default for CatchSection {
    fn default() -> Self {
        Self {
            size: 128,
            ball_size: 4,
            paddle_width: 20,
            paddle_height: 4,
            paddle_speed: 8,
            // 15 steps a ball: a landing falls inside most 16-step imaginations.
            fall_speed: 8,
            max_drift: 2,
            balls: 10,
            background: true,
            keys: false,
        }
    }
}

/// Where object features come from.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ExtractorKind {
    /// The embedded, model-free extractor prompted by the annotation set.
    #[default]
    Builtin,
    /// Cutie (the paper's extractor) as ONNX graphs in `objects.model_dir` (`models/README.md`).
    Cutie,
    /// SAM2 as ONNX graphs in `objects.model_dir`: the 256-d object pointer per object.
    Sam2,
    /// No object features (only valid with `world_model.modules = "visual"`).
    None,
}

/// `[objects]`: the K tracked objects and how their features are extracted.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ObjectsSection {
    pub extractor: ExtractorKind,
    /// Object names in id order; K = `names.len()` (`num_objects` in `atari100k.csv`).
    pub names: Vec<String>,
    /// Annotation set directory (frames/, masks/, objects.toml); a relative path is looked up in
    /// the working directory, then in the source tree octorm was built from.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub annotations: Option<PathBuf>,
    /// For `cutie` and `sam2`: the export folder holding `manifest.json` and its graphs
    /// (`models/README.md`); a relative path is looked up like `annotations`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub model_dir: Option<PathBuf>,
    /// When set, the extractor must make features of this length (2048 for the paper's Cutie,
    /// 256 for SAM2): a guard against pointing `model_dir` at the wrong export.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub feature_dim: Option<usize>,
    pub onnx: OnnxSection,
}

/// `[objects.onnx]`: how ONNX Runtime runs the `cutie` and `sam2` graphs.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OnnxSection {
    /// The ONNX Runtime shared library (`libonnxruntime.so`). Unset: `ORT_DYLIB_PATH`, then the
    /// `onnxruntime` Python wheel of `python3` (or the project's `.venv`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub library: Option<PathBuf>,
    /// Intra-op threads per graph; 0 lets ONNX Runtime choose (one per core).
    pub threads: usize,
    pub provider: OnnxProvider,
    /// Cutie: restart the frame counters before the first episode as before every other one
    /// (octorm's earlier behaviour). Off (OC-STORM's): the prompt flows into the first episode,
    /// whose memory frames fall one frame earlier; only later episode starts clear.
    pub cutie_reset_after_prompt: bool,
    /// SAM2: keep the memory in float32. Off (upstream's): each frame's memory is rounded to
    /// bfloat16, as `SAM2VideoPredictor` stores it.
    pub sam2_fp32_memory: bool,
    /// SAM2: encode an annotation frame's memory from its binary mask. Off (upstream's): from
    /// the mask's round trip (x20 - 10, antialiased to a quarter, bilinear back, `> 0`).
    pub sam2_binary_prompt_mask: bool,
    /// Whether the command's compute device (`--device`) is a GPU, for `provider = "auto"`; set
    /// by `train` and `eval`, never read from a config. `None` (commands without `--device`:
    /// `extract`, `bench extractor`): the extractor is the only computation, so `"auto"` takes
    /// CUDA whenever the library has it.
    #[serde(skip)]
    pub gpu_device: Option<bool>,
}

/// Which ONNX Runtime execution provider runs the graphs; the extractor's `describe()` line
/// says which one it got.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OnnxProvider {
    /// CUDA when the runtime library has its provider (the `onnxruntime-gpu` wheel) and the
    /// run's `--device` is a GPU (`cuda`, `wgpu`), else the CPU (so `--device flex` keeps every
    /// computation on the CPU); a CUDA provider that cannot start (no GPU) also falls back to
    /// the CPU, with a warning.
    #[default]
    Auto,
    Cpu,
    /// CUDA, or an error when the runtime library has no CUDA provider (never a silent CPU run).
    Cuda,
}

/// How the actor reads held keys (`"pairs"`, the reference's, or `"independent"`).
pub use crate::agent::policy::KeyPolicy;
/// The sequence model and step heads (`"storm"`, `"spatial_temporal"`); the model's own type.
pub use crate::model::Backbone;
/// How held keys enter the world model (`"pairs"`, the reference's, or `"bits"`).
pub use crate::model::KeyEncoding;
/// Which input modules the world model uses (`"both"`, `"objects"`, `"visual"`); the model's
/// own type, so the setting means exactly what the model does with it.
pub use crate::model::ModuleSelection as Modules;

/// The actor-critic's options where the paper's text and the code behind its scores differ;
/// the agent's own types, documented there.
pub use crate::agent::returns::{LambdaBootstrap, NormStart, ReturnPercentile};
pub use crate::agent::{CriticInit, SlowCriticTarget};
/// How replay stores object features (`f32`, the reference; `f16`, half the memory).
pub use crate::replay::Precision as ReplayPrecision;
pub use crate::replay::RecencyMixture;

/// `[world_model]`: categorical VAEs, the spatial-temporal transformer, heads, losses, optimiser.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WorldModelSection {
    pub modules: Modules,
    /// `"storm"` (visual only: temporal blocks, a ReLU stem, MLP reward and termination
    /// decoders, as the reference's visual-only agent) or `"spatial_temporal"` (OC-STORM's
    /// spatial and temporal blocks and query-token heads). Unset: the reference's for
    /// `modules`, STORM for `"visual"`, else spatial-temporal.
    pub backbone: Option<Backbone>,
    /// Held keys (Hollow Knight) in the tokens: `"pairs"` (a one-hot pair per key, the
    /// reference's) or `"bits"` (one 0/1 input per key).
    pub key_encoding: KeyEncoding,
    pub object_categoricals: usize,
    pub object_classes: usize,
    /// Width of the object encoder/decoder MLPs (encoder obj_dim -> hidden -> hidden -> embed,
    /// decoder latent -> hidden x 3 -> obj_dim).
    pub object_hidden: usize,
    /// Width of the object embedding the posterior logits are read from.
    pub object_embed: usize,
    pub visual_categoricals: usize,
    pub visual_classes: usize,
    /// Channels of the first conv; doubled at each of the stride-2 stages.
    pub visual_channels: usize,
    /// Stride-2 conv stages; `env.image_size / 2^visual_stages` is the final feature map side.
    pub visual_stages: usize,
    /// Uniform mixture weight of the categorical latents (1% unimix).
    pub unimix: f64,
    pub d_model: usize,
    pub num_layers: usize,
    pub num_heads: usize,
    pub ffn_hidden: usize,
    pub dropout: f64,
    /// Longest sequence the temporal position embedding covers.
    pub max_seq_len: usize,
    pub reward_bins: usize,
    /// Range of the two-hot bins, in symlog space.
    pub reward_low: f64,
    pub reward_high: f64,
    /// KL free bits (nats), applied per object before averaging.
    pub free_bits: f64,
    pub reconstruction_weight: f64,
    pub reward_weight: f64,
    pub termination_weight: f64,
    /// The reference's 0.5 (the paper's appendix writes 1).
    pub dynamics_weight: f64,
    /// The reference's 0.1 (the paper's appendix writes 0.5).
    pub representation_weight: f64,
    pub learning_rate: f64,
    pub adam_epsilon: f64,
    /// Global-norm gradient clip.
    pub grad_clip: f64,
}

impl Default for WorldModelSection {
    fn default() -> Self {
        let m = WorldModelConfig::default();
        let w = m.loss_weights;
        Self {
            modules: m.modules,
            backbone: None,
            key_encoding: m.key_encoding,
            object_categoricals: m.object_categoricals,
            object_classes: m.object_classes,
            object_hidden: m.object_hidden,
            object_embed: m.object_embed,
            visual_categoricals: m.visual_categoricals,
            visual_classes: m.visual_classes,
            visual_channels: m.visual_channels,
            // The model names the side the encoder stops at; the TOML, the halvings to it.
            visual_stages: (m.image_size / m.vis_final_width).ilog2() as usize,
            unimix: widen(m.unimix),
            d_model: m.d_model,
            num_layers: m.num_layers,
            num_heads: m.num_heads,
            ffn_hidden: m.ffn_hidden,
            dropout: m.dropout,
            max_seq_len: m.max_seq_len,
            reward_bins: m.reward_bins,
            reward_low: widen(m.reward_low),
            reward_high: widen(m.reward_high),
            free_bits: widen(m.free_bits),
            // One TOML weight sets both modules' reconstruction terms.
            reconstruction_weight: widen(w.reconstruction_objects),
            reward_weight: widen(w.reward),
            termination_weight: widen(w.termination),
            dynamics_weight: widen(w.dynamics),
            representation_weight: widen(w.representation),
            learning_rate: m.learning_rate,
            adam_epsilon: widen(m.adam_epsilon),
            grad_clip: widen(m.grad_clip),
        }
    }
}

/// `[agent]`: the DreamerV3-style actor-critic (docs/method.md section 4).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AgentSection {
    pub hidden: usize,
    pub layers: usize,
    pub critic_bins: usize,
    pub gamma: f64,
    pub lambda: f64,
    pub entropy_coef: f64,
    pub learning_rate: f64,
    pub adam_epsilon: f64,
    pub grad_clip: f64,
    pub slow_critic_decay: f64,
    pub return_norm_decay: f64,
    pub return_percentile_low: f64,
    pub return_percentile_high: f64,
    /// The critic's second target: `"lambda_return"` (the λ-return from the slow critic's
    /// values, the reference) or `"value"` (the slow critic's value, the paper's text).
    pub slow_critic_target: SlowCriticTarget,
    /// The value a λ-return step blends: `"current"` (v_t, the reference) or `"next"`
    /// (v_{t+1}, DreamerV3's equation).
    pub lambda_bootstrap: LambdaBootstrap,
    /// Where the percentile EMAs start: `"zero"` (the reference) or `"first_batch"`.
    pub return_norm_start: NormStart,
    /// How a batch's percentile is read: `"kth_value"` (the k-th smallest return, k =
    /// floor(q n): the reference) or `"linear"` (interpolated: DreamerV3).
    pub return_percentile: ReturnPercentile,
    /// The critic's output layer: `"random"` (the reference) or `"zeros"` (DreamerV3).
    pub critic_init: CriticInit,
    /// Held keys (Hollow Knight) in the actor: `"pairs"` (two logits per key, a softmax over up
    /// and down: the reference's) or `"independent"` (one logit per key, a sigmoid).
    pub key_policy: KeyPolicy,
}

impl Default for AgentSection {
    fn default() -> Self {
        // Features and actions only size the networks, which these settings do not.
        let a = AgentConfig::paper(1, PolicyKind::Categorical(2));
        Self {
            hidden: a.hidden,
            layers: a.layers,
            critic_bins: a.critic_bins,
            gamma: widen(a.gamma),
            lambda: widen(a.lambda),
            entropy_coef: widen(a.entropy_coef),
            learning_rate: a.learning_rate,
            adam_epsilon: widen(a.adam_epsilon),
            grad_clip: widen(a.grad_clip),
            slow_critic_decay: widen(a.slow_critic_decay),
            return_norm_decay: widen(a.return_norm_decay),
            return_percentile_low: widen(a.return_percentile_low),
            return_percentile_high: widen(a.return_percentile_high),
            slow_critic_target: a.slow_critic_target,
            lambda_bootstrap: a.lambda_bootstrap,
            return_norm_start: a.return_norm_start,
            return_percentile: a.return_percentile,
            critic_init: a.critic_init,
            key_policy: KeyPolicy::default(),
        }
    }
}

/// `[train]`: the schedule (docs/method.md section 5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainSection {
    /// Environment (agent) steps in the run: the Atari 100k budget.
    pub total_steps: u64,
    pub seed: u64,
    /// World-model gradient steps per environment step.
    pub train_ratio: f64,
    /// Random-policy steps before training starts.
    pub warmup_steps: u64,
    pub batch_size: usize,
    pub batch_length: usize,
    /// Imagined trajectories per actor-critic update.
    pub imagine_batch_size: usize,
    pub imagine_context: usize,
    pub imagine_horizon: usize,
    /// Actor-critic schedule: every `imagine_every`-th world-model update imagines
    /// `imagine_every x imagine_batch_size` trajectories in one batch and runs `imagine_every`
    /// actor-critic updates on its slices, importance-weighted against the actor that imagined
    /// them. 4 is the reference's code (`ppo_ratio`); 1 is one imagination and one on-policy
    /// update after every world-model update (the paper's text). Both average one actor-critic
    /// update per world-model update.
    pub imagine_every: usize,
    /// Real steps of history the world model sees when acting: 8 in the reference's code
    /// (`eval_context_length`, used in training and evaluation), 16 in the paper's table.
    pub env_context: usize,
    /// How that history is encoded: `"reencode"` (every step, the whole context with the
    /// current encoders, as the reference) or `"cached"` (each step's posterior kept from when
    /// it was seen; one frame encoded a step, faster).
    pub acting_context: ActingContext,
    /// Probability of a uniformly random action while acting.
    pub epsilon: f64,
    /// Cap on training episodes, in agent steps (OC-STORM used 5,000).
    pub max_episode_steps: u64,
    pub replay_capacity: u64,
    /// How replay stores object features: `"f32"` (the reference) or `"f16"` (half the memory:
    /// 1.23 GB less at 100k steps of K = 3 Cutie features).
    pub replay_precision: ReplayPrecision,
    /// Share of replay samples drawn recency-weighted (the rest uniform).
    pub recency_fraction: f64,
    /// `"per_sample"`: each sample is recency-weighted with probability `recency_fraction`,
    /// a draw from the mixture (the reference); `"fixed_split"`: exactly that share of each
    /// batch.
    pub recency_mixture: RecencyMixture,
    /// Recency weight base: an episode `n` episodes old weighs `recency_base^-n`.
    pub recency_base: f64,
    /// Environment steps between checkpoints.
    pub checkpoint_every: u64,
    /// A random policy's mean episode return, shown beside the recent returns in the progress
    /// line and `train.log`. Unset: measured over the episodes that end during the warm-up
    /// (random actions), else the Atari 100k table's random score of the game.
    pub random_baseline: Option<f64>,
}

impl Default for TrainSection {
    fn default() -> Self {
        Self {
            total_steps: 100_000,
            seed: 0,
            train_ratio: 1.0,
            warmup_steps: 1024,
            batch_size: 32,
            batch_length: 32,
            imagine_batch_size: 512,
            imagine_context: 4,
            imagine_horizon: 16,
            imagine_every: 4,
            env_context: 8,
            acting_context: ActingContext::default(),
            epsilon: 0.01,
            max_episode_steps: 5000,
            replay_capacity: 100_000,
            replay_precision: ReplayPrecision::F32,
            recency_fraction: 0.5,
            recency_mixture: RecencyMixture::default(),
            recency_base: 1.25,
            checkpoint_every: 10_000,
            random_baseline: None,
        }
    }
}

/// How the acting history is encoded (`train.acting_context`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActingContext {
    /// The whole context re-encoded every step with the current encoders (the reference).
    #[default]
    Reencode,
    /// Each step's posterior sample kept from when it was seen.
    Cached,
}

/// `[eval]`: scoring a trained agent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvalSection {
    pub episodes: u32,
    pub seed: u64,
    /// Take the most probable action instead of sampling (the reference's evaluation does).
    pub greedy: bool,
}

impl Default for EvalSection {
    fn default() -> Self {
        Self {
            episodes: 20,
            seed: 1_000_000,
            greedy: true,
        }
    }
}

/// How progress is shown.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Progress {
    /// A progress bar on a terminal, plain log lines otherwise.
    #[default]
    Auto,
    Bar,
    Plain,
}

/// `[logging]`: where runs go and how often they report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LoggingSection {
    /// Parent directory of `<name>-<timestamp>/` run directories.
    pub run_root: PathBuf,
    /// Environment steps between metric lines.
    pub log_every: u64,
    pub progress: Progress,
}

impl Default for LoggingSection {
    fn default() -> Self {
        Self {
            run_root: PathBuf::from("runs"),
            log_every: 1000,
            progress: Progress::Auto,
        }
    }
}
