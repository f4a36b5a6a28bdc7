//! The CPU kernels under the method: fused operations on burn-flex with their own backward
//! passes, registered with autodiff as backend extensions. Each public entry point takes and
//! returns burn tensors and falls back to burn's own ops off flex (wgpu, cuda) or in other
//! dtypes, so the model code in [`crate::model`] calls one function whatever the device.
//!
//! By role:
//! - operations: [`conv`] (strided and transposed convolutions, the fused inference conv +
//!   batch norm + SiLU), [`linear`], [`norm_act`] (batch norm + SiLU), [`layer_norm`]
//!   (alone or + SiLU), [`activation`] (SiLU, softmax, log-softmax, the latents' mixed
//!   log-softmax), [`decode_attention`] (one cached step of attention), [`adam`] (the
//!   optimiser's update in one pass);
//! - shared by them: [`flex`] (which tensors the kernels take, their f32 data, building
//!   results), [`vector`] (branch-free `exp`/`ln`/sigmoid and lane sums), [`autodiff`] (the
//!   tracked/untracked wrapper of a fused op), `simd` (the AVX2 second compilation).
//!
//! Every kernel is tested against burn's ops on the same inputs (values and gradients) next to
//! its code.

pub mod activation;
pub mod adam;
pub(crate) mod autodiff;
pub mod conv;
pub mod decode_attention;
pub(crate) mod flex;
pub mod layer_norm;
pub mod linear;
pub mod norm_act;
pub(crate) mod simd;
pub(crate) mod vector;
