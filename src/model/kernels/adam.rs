//! Adam as one pass per parameter tensor on the CPU (burn-flex).
//!
//! burn's `Adam` computes its step from tensor operations: the two moments, the bias-corrected
//! update and the new parameter take about fourteen single-threaded passes over each tensor,
//! each into a fresh allocation (the world model has 22 M parameters). Here one parallel pass
//! reads gradient, moments and parameter and writes the new ones, in the same floating-point
//! operations as burn's, in the same order, so the results are bit for bit burn's. Measured on
//! this project's 2-core machine (`octorm bench world-model target-both-k2 --parts train`,
//! three pairs alternated with burn's Adam): 4.47–5.32 s → 4.47–5.09 s per gradient step, a
//! few percent at most, inside the machine's noise.
//!
//! [`FusedAdam`] keeps burn's `AdamState` as its state, so the optimiser's record in a
//! checkpoint is unchanged, and takes burn's own `Adam` for other backends, dtypes, AMSGrad or
//! weight decay (none of which octorm configures).

use super::flex::{f32_data, on_flex_f32};
use super::simd::vectorised;
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, TensorMetadata, backend_extension};
use burn::optim::{
    Adam, AdamConfig, AdamState, AdaptiveMomentumState, LearningRate, ModuleOptimizer, Optimizer,
};
use burn::tensor::{DType, Device, Tensor, TensorData};
use rayon::prelude::*;

/// The scalars of one Adam step (see [`FusedAdam`]).
#[derive(Debug, Clone, Copy)]
pub struct AdamStep {
    pub beta_1: f32,
    pub beta_2: f32,
    /// `sqrt(1 - β2^t) / (1 - β1^t)`.
    pub combined_factor: f32,
    /// `ε sqrt(1 - β2^t)`.
    pub epsilon: f32,
    pub lr: f32,
}

/// One Adam step over a parameter tensor.
#[backend_extension(Flex, Autodiff)]
pub trait FusedAdamStep: Backend {
    /// The new parameter and moments `(param, m, v)`.
    #[allow(clippy::too_many_arguments)]
    fn fused_adam_step(
        param: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        m: FloatTensor<Self>,
        v: FloatTensor<Self>,
        beta_1: f32,
        beta_2: f32,
        combined_factor: f32,
        epsilon: f32,
        lr: f32,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
}

/// Elements per parallel task.
const CHUNK: usize = 1 << 15;

impl FusedAdamStep for Flex {
    fn fused_adam_step(
        param: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        m: FloatTensor<Self>,
        v: FloatTensor<Self>,
        beta_1: f32,
        beta_2: f32,
        combined_factor: f32,
        epsilon: f32,
        lr: f32,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let [param, grad, m, v] = [&param, &grad, &m, &v].map(f32_data);
        for t in [&grad, &m, &v] {
            assert_eq!(
                t.shape().as_slice(),
                param.shape().as_slice(),
                "Adam's gradient and moments differ from the parameter's shape"
            );
        }
        let n = param.shape().num_elements();
        let (mut p_out, mut m_out, mut v_out) = (vec![0f32; n], vec![0f32; n], vec![0f32; n]);
        let (ps, gs, ms, vs): (&[f32], &[f32], &[f32], &[f32]) =
            (param.storage(), grad.storage(), m.storage(), v.storage());
        let (f1, f2) = (1.0 - beta_1, 1.0 - beta_2);
        p_out
            .par_chunks_mut(CHUNK)
            .zip(m_out.par_chunks_mut(CHUNK).zip(v_out.par_chunks_mut(CHUNK)))
            .zip(ps.par_chunks(CHUNK).zip(gs.par_chunks(CHUNK)))
            .zip(ms.par_chunks(CHUNK).zip(vs.par_chunks(CHUNK)))
            .for_each(|(((po, (mo, vo)), (p, g)), (m, v))| {
                vectorised(
                    #[inline(always)]
                    || {
                        let outs = po.iter_mut().zip(mo.iter_mut()).zip(vo.iter_mut());
                        let ins = p.iter().zip(g).zip(m.iter().zip(v));
                        for (((po, mo), vo), ((&p, &g), (&m, &v))) in outs.zip(ins) {
                            // burn's order: moment_1 b1 + g f1; moment_2 b2 + g² f2;
                            // m cf / (sqrt(v) + ε'); param - update lr.
                            let m = m * beta_1 + g * f1;
                            let v = v * beta_2 + (g * g) * f2;
                            let update = (m * combined_factor) / (v.sqrt() + epsilon);
                            *mo = m;
                            *vo = v;
                            *po = p - update * lr;
                        }
                    },
                )
            });
        let shape = param.shape().to_vec();
        let make = |values| FlexTensor::from_data(TensorData::new(values, shape.clone()));
        (make(p_out), make(m_out), make(v_out))
    }
}

impl<B: Backend, C: burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy> FusedAdamStep
    for Autodiff<B, C>
{
    fn fused_adam_step(
        _param: FloatTensor<Self>,
        _grad: FloatTensor<Self>,
        _m: FloatTensor<Self>,
        _v: FloatTensor<Self>,
        _beta_1: f32,
        _beta_2: f32,
        _combined_factor: f32,
        _epsilon: f32,
        _lr: f32,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        // burn's optimiser hands over the inner tensors; an autodiff one here is a bug.
        panic!("the fused Adam step runs on the inner (non-autodiff) tensors");
    }
}

/// burn's Adam (no weight decay, no AMSGrad) as one pass per tensor on flex (see the module
/// doc); burn's own `Adam` elsewhere.
#[derive(Clone)]
pub struct FusedAdam {
    burn: Adam,
    beta_1: f32,
    beta_2: f32,
    epsilon: f32,
}

impl FusedAdam {
    /// The optimiser of `AdamConfig::new()` with these betas and epsilon, as a module optimiser.
    pub fn module_optimizer(beta_1: f32, beta_2: f32, epsilon: f32) -> ModuleOptimizer {
        let burn = AdamConfig::new()
            .with_beta_1(beta_1)
            .with_beta_2(beta_2)
            .with_epsilon(epsilon)
            .build();
        ModuleOptimizer::from(Self {
            burn,
            beta_1,
            beta_2,
            epsilon,
        })
    }

    /// The scalars of the step that makes the moments' count `time`.
    pub fn scalars(&self, time: usize, lr: LearningRate) -> AdamStep {
        let t = time as i32;
        let bias_correction2_sqrt = (1.0 - self.beta_2.powi(t)).sqrt();
        AdamStep {
            beta_1: self.beta_1,
            beta_2: self.beta_2,
            combined_factor: bias_correction2_sqrt / (1.0 - self.beta_1.powi(t)),
            epsilon: self.epsilon * bias_correction2_sqrt,
            lr: lr as f32,
        }
    }
}

impl Optimizer for FusedAdam {
    type State<const D: usize> = AdamState<D>;

    fn step<const D: usize>(
        &self,
        lr: LearningRate,
        tensor: Tensor<D>,
        grad: Tensor<D>,
        state: Option<Self::State<D>>,
    ) -> (Tensor<D>, Option<Self::State<D>>) {
        let amsgrad = state
            .as_ref()
            .is_some_and(|s| s.momentum.max_moment_2.is_some());
        // The moments are moved to the parameter's device below; only their dtype decides.
        let moments_f32 = state.as_ref().is_none_or(|s| {
            s.momentum.moment_1.dtype() == DType::F32 && s.momentum.moment_2.dtype() == DType::F32
        });
        let same_device = grad.device() == tensor.device();
        if amsgrad || !moments_f32 || !on_flex_f32(&tensor) || !same_device {
            return self.burn.step(lr, tensor, grad, state);
        }
        // A first step from zero moments: b1 · 0 + g f1 is exactly burn's g f1.
        // A state loaded from a checkpoint sits on the training (autodiff) device; the kernel
        // takes every operand on the parameter's own (inner) device.
        let device = tensor.device();
        let (m, v, time) = match state {
            Some(s) => (
                s.momentum.moment_1.to_device(&device),
                s.momentum.moment_2.to_device(&device),
                s.momentum.time,
            ),
            None => (grad.zeros_like(), grad.zeros_like(), 0),
        };
        let time = time + 1;
        let s = self.scalars(time, lr);
        let (p, m, v) = <Dispatch as FusedAdamStep>::fused_adam_step(
            tensor.into_dispatch(),
            grad.into_dispatch(),
            m.into_dispatch(),
            v.into_dispatch(),
            s.beta_1,
            s.beta_2,
            s.combined_factor,
            s.epsilon,
            s.lr,
        );
        let momentum =
            AdaptiveMomentumState::new(time, Tensor::from_dispatch(m), Tensor::from_dispatch(v));
        (Tensor::from_dispatch(p), Some(AdamState::new(momentum)))
    }

    fn to_device<const D: usize>(mut state: Self::State<D>, device: &Device) -> Self::State<D> {
        state.momentum = state.momentum.to_device(device);
        state
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::{Linear, LinearConfig};
    use burn::optim::GradientsParams;
    use burn::tensor::Distribution;

    fn grads(model: &Linear, x: &Tensor<2>) -> GradientsParams {
        let loss = model.forward(x.clone()).square().sum();
        GradientsParams::from_grads(loss.backward(), model)
    }

    fn params(model: &Linear) -> Vec<Vec<f32>> {
        let mut out = vec![
            model
                .weight
                .val()
                .inner()
                .into_data()
                .try_to_vec::<f32>()
                .unwrap(),
        ];
        if let Some(b) = &model.bias {
            out.push(b.val().inner().into_data().try_to_vec::<f32>().unwrap());
        }
        out
    }

    /// Four steps from the same start give the same parameters as burn's Adam (the same
    /// operations in the same order), and a state saved by burn's Adam loads into the fused one
    /// and continues identically: checkpoints of either are interchangeable.
    #[test]
    fn steps_and_records_match_burns_adam() {
        let device = Device::flex().autodiff();
        device.seed(19);
        // 33 x 37 weights: more than one parallel chunk would need 2^15, so also a wide layer.
        for [d_in, d_out] in [[33, 37], [300, 200]] {
            let start = LinearConfig::new(d_in, d_out).init(&device);
            let x = Tensor::<2>::random([8, d_in], Distribution::Normal(0.0, 1.0), &device);
            let adam = || AdamConfig::new().with_epsilon(1e-5).init();
            let (mut burn_optim, mut fused_optim) =
                (adam(), FusedAdam::module_optimizer(0.9, 0.999, 1e-5));
            let (mut a, mut b) = (start.clone(), start.clone());
            for step in 0..4 {
                let lr = 1e-3 * (step + 1) as f64;
                a = burn_optim.step(lr, a.clone(), grads(&a, &x));
                b = fused_optim.step(lr, b.clone(), grads(&b, &x));
                assert_eq!(params(&a), params(&b), "{d_in}x{d_out} step {step}");
            }
            let dir = tempfile::tempdir().unwrap();
            let file = dir.path().join("o.bpk");
            fused_optim.save(&file).unwrap();
            let mut via_file = FusedAdam::module_optimizer(0.9, 0.999, 1e-5)
                .load(&file)
                .unwrap();
            let c = via_file.step(1e-3, b.clone(), grads(&b, &x));
            let d = fused_optim.step(1e-3, b.clone(), grads(&b, &x));
            assert_eq!(params(&c), params(&d), "{d_in}x{d_out} through a file");
            let mut resumed =
                FusedAdam::module_optimizer(0.9, 0.999, 1e-5).load_record(burn_optim.to_record());
            let a = burn_optim.step(1e-3, a.clone(), grads(&a, &x));
            let b = resumed.step(1e-3, b.clone(), grads(&b, &x));
            assert_eq!(params(&a), params(&b), "{d_in}x{d_out} after the record");
        }
    }
}
