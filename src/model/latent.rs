//! Categorical latents: uniform mixing, straight-through sampling, KL divergence and free bits.
//!
//! Distributions are carried as normalised log-probabilities over the last axis.
//!
//! Drawing from them is one pass on the CPU (burn-flex): burn's `categorical` is about ten
//! single-threaded passes (exp, sum, divide, cumulative sum, compare, count, clamp, one-hot,
//! then the straight-through sum), each over every class of every categorical, at every
//! imagined step and in every encoding. Here each row walks its own cumulative sum against the
//! same uniform draw, rows in parallel, and writes its one-hot row. Other backends and dtypes
//! run burn's ops.

use super::kernels::activation::{log_softmax, unimix_log_softmax};
use super::kernels::flex::{f32_data, on_flex_f32};
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{
    Autodiff, AutodiffBackend, Backend, Dispatch, Flex, TensorMetadata, backend_extension,
};
use burn::tensor::{Distribution, Int, Tensor, TensorData};
use rayon::prelude::*;

/// One categorical draw per row, as a one-hot row.
#[backend_extension(Flex, Autodiff)]
pub trait FusedCategorical: Backend {
    /// One-hot rows `[rows, classes]`: row `r` is class `i`, the number of classes whose
    /// cumulative probability (of `exp(log_probs[r])`, normalised) is below `uniform[r]`, as
    /// burn's `categorical` counts (clamped to the last class).
    fn categorical_one_hot(
        log_probs: FloatTensor<Self>,
        uniform: FloatTensor<Self>,
    ) -> FloatTensor<Self>;
}

/// Rows per parallel task: about this many values.
const CHUNK: usize = 1 << 14;

impl FusedCategorical for Flex {
    fn categorical_one_hot(
        log_probs: FloatTensor<Self>,
        uniform: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        let (lp, u) = (f32_data(&log_probs), f32_data(&uniform));
        let shape = lp.shape().to_vec();
        let classes = *shape.last().expect("log-probabilities have a class axis");
        let (lps, us): (&[f32], &[f32]) = (lp.storage(), u.storage());
        let rows = lps.len().checked_div(classes).unwrap_or(0);
        assert_eq!(us.len(), rows, "one uniform draw per categorical");
        let mut out = vec![0f32; lps.len()];
        if rows == 0 {
            return FlexTensor::from_data(TensorData::new(out, shape));
        }
        let per = (CHUNK / classes).max(1);
        out.par_chunks_mut(per * classes)
            .zip(lps.par_chunks(per * classes).zip(us.par_chunks(per)))
            .for_each(|(out, (lps, us))| {
                let rows = out.chunks_exact_mut(classes).zip(lps.chunks_exact(classes));
                for ((out, lp), &u) in rows.zip(us) {
                    // `out` holds the probabilities until the class is known.
                    for (o, &l) in out.iter_mut().zip(lp) {
                        *o = l.exp();
                    }
                    let total: f32 = out.iter().sum();
                    let mut cumulative = 0f32;
                    let mut below = 0;
                    for &p in out.iter() {
                        cumulative += p / total;
                        below += usize::from(cumulative < u);
                    }
                    out.fill(0.0);
                    out[below.min(classes - 1)] = 1.0;
                }
            });
        FlexTensor::from_data(TensorData::new(out, shape))
    }
}

impl<B: Backend + FusedCategorical, C: CheckpointStrategy> FusedCategorical for Autodiff<B, C> {
    // A draw has no gradient: the one-hot rows are a new, untracked leaf.
    fn categorical_one_hot(
        log_probs: FloatTensor<Self>,
        uniform: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        Self::from_inner(B::categorical_one_hot(
            log_probs.into_primitive(),
            uniform.into_primitive(),
        ))
    }
}

/// Log-probabilities of `(1 - unimix) * softmax(logits) + unimix / classes` over the last axis.
///
/// The uniform floor keeps every class possible, which bounds the KL terms and the gradients of
/// the straight-through estimator.
///
/// # Shapes
/// - `logits`: `[..., classes]`
/// - output: `[..., classes]`
pub fn unimix_log_probs<const D: usize>(logits: Tensor<D>, unimix: f32) -> Tensor<D> {
    if unimix == 0.0 {
        return log_softmax(logits);
    }
    unimix_log_softmax(logits, unimix)
}

/// Draws one class per categorical and returns `onehot + probs - sg(probs)`: the value is the
/// one-hot sample, the gradient is that of the probabilities.
///
/// Uses the random generator of the tensor's device.
///
/// # Shapes
/// - `log_probs`: `[..., classes]`
/// - output: `[..., classes]`
pub fn straight_through_sample<const D: usize>(log_probs: Tensor<D>) -> Tensor<D> {
    let onehot = sample_one_hot(log_probs.clone().detach());
    // Off the autodiff graph (imagination, acting) there is no gradient to carry, and the sum
    // below would only add rounding to the one-hot value.
    if !log_probs.is_tracked() {
        return onehot;
    }
    let probs = log_probs.exp();
    onehot + probs.clone() - probs.detach()
}

/// The most likely class of each categorical as a one-hot vector (no gradient).
///
/// # Shapes
/// - `log_probs`: `[..., classes]`
/// - output: `[..., classes]`
pub fn mode_one_hot<const D: usize>(log_probs: Tensor<D>) -> Tensor<D> {
    let shape = log_probs.shape();
    let classes = shape[D - 1];
    let rows = shape.num_elements() / classes;
    let index: Tensor<2, Int> = log_probs.detach().reshape([rows, classes]).argmax(1);
    let onehot: Tensor<2> = index.squeeze_dim::<1>(1).one_hot::<2>(classes).float();
    onehot.reshape(shape)
}

/// One draw per row of `log_probs`, as one-hot vectors, fused on flex (see the module doc).
/// Either path draws one uniform number per row from the device's generator, as burn's
/// `categorical` does.
fn sample_one_hot<const D: usize>(log_probs: Tensor<D>) -> Tensor<D> {
    let shape = log_probs.shape();
    let classes = shape[D - 1];
    let rows = shape.num_elements() / classes;
    // Draws given from outside (the parity tests) replace the generator's, nothing else.
    let given = super::draws::take(rows, "a latent sample");
    if !on_flex_f32(&log_probs) {
        let Some(uniforms) = given else {
            return burn_one_hot(log_probs.exp(), rows, classes).reshape(shape);
        };
        let device = log_probs.device();
        let probs = log_probs
            .exp()
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .expect("f32 probabilities");
        let mut onehot = vec![0f32; rows * classes];
        for (r, c) in super::draws::inverse_cdf(&probs, classes, &uniforms)
            .into_iter()
            .enumerate()
        {
            onehot[r * classes + c] = 1.0;
        }
        return Tensor::<2>::from_data(TensorData::new(onehot, [rows, classes]), &device)
            .reshape(shape);
    }
    let uniform = match given {
        Some(u) => Tensor::<2>::from_data(TensorData::new(u, [rows, 1]), &log_probs.device()),
        None => Tensor::<2>::random(
            [rows, 1],
            Distribution::Uniform(0.0, 1.0),
            &log_probs.device(),
        ),
    };
    let onehot = Tensor::<2>::from_dispatch(<Dispatch as FusedCategorical>::categorical_one_hot(
        log_probs.reshape([rows, classes]).into_dispatch(),
        uniform.into_dispatch(),
    ));
    onehot.reshape(shape)
}

/// burn's draw: one class per row of `probs` `[rows, classes]`, one-hot.
fn burn_one_hot<const D: usize>(probs: Tensor<D>, rows: usize, classes: usize) -> Tensor<2> {
    let index: Tensor<2, Int> = probs.reshape([rows, classes]).categorical(1);
    index.squeeze_dim::<1>(1).one_hot::<2>(classes).float()
}

/// `KL(p || q)` per categorical, summed over classes (the last axis is kept with size 1).
///
/// # Shapes
/// - `log_p`, `log_q`: `[..., classes]`
/// - output: `[..., 1]`
pub fn categorical_kl<const D: usize>(log_p: Tensor<D>, log_q: Tensor<D>) -> Tensor<D> {
    let p = log_p.clone().exp();
    (p * (log_p - log_q)).sum_dim(D - 1)
}

/// Free bits: the KL is not pushed below `free_bits`, so latents keep some information.
///
/// # Shapes
/// - `kl`: any
/// - output: same as `kl`
pub fn free_bits<const D: usize>(kl: Tensor<D>, free_bits: f32) -> Tensor<D> {
    kl.clamp_min(free_bits)
}

/// The KL term of object latents: summed over categoricals, averaged over batch and time per
/// object, clipped at `free_bits` per object, then averaged over objects. Returns the clipped loss
/// and the unclipped mean KL (for logging).
///
/// # Shapes
/// - `log_p`, `log_q`: `[batch, time, objects, categoricals, classes]`
/// - outputs: `[1]`, `[1]`
pub fn object_kl_loss(log_p: Tensor<5>, log_q: Tensor<5>, bits: f32) -> (Tensor<1>, Tensor<1>) {
    let [b, t, k, c, _] = log_p.dims();
    let kl: Tensor<3> = categorical_kl(log_p, log_q)
        .reshape([b, t, k, c])
        .sum_dim(3)
        .reshape([b, t, k]);
    let raw = kl.clone().mean().reshape([1]);
    let per_object: Tensor<1> = kl.reshape([b * t, k]).mean_dim(0).reshape([k]);
    (free_bits(per_object, bits).mean().reshape([1]), raw)
}

/// The KL term of the visual latent: summed over categoricals, averaged over batch and time,
/// clipped at `free_bits`. Returns the clipped loss and the unclipped mean KL.
///
/// # Shapes
/// - `log_p`, `log_q`: `[batch, time, categoricals, classes]`
/// - outputs: `[1]`, `[1]`
pub fn visual_kl_loss(log_p: Tensor<4>, log_q: Tensor<4>, bits: f32) -> (Tensor<1>, Tensor<1>) {
    let [b, t, c, _] = log_p.dims();
    let kl = categorical_kl(log_p, log_q).reshape([b * t, c]).sum_dim(1);
    let raw = kl.mean().reshape([1]);
    (free_bits(raw.clone(), bits), raw)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, Distribution, Tolerance};

    fn scalar(t: Tensor<1>) -> f32 {
        t.into_data().try_to_vec::<f32>().unwrap()[0]
    }

    #[test]
    fn unimix_floors_probabilities_and_normalises() {
        let device = Device::flex();
        let logits = Tensor::<2>::from_floats([[100.0, 0.0, 0.0, 0.0]], &device);
        let probs = unimix_log_probs(logits, 0.01).exp();
        let expected = Tensor::<2>::from_floats([[0.99 + 0.0025, 0.0025, 0.0025, 0.0025]], &device);
        probs
            .into_data()
            .assert_approx_eq::<f32>(&expected.into_data(), Tolerance::absolute(1e-6));
    }

    #[test]
    fn straight_through_value_is_one_hot_and_gradient_is_probs() {
        let device = Device::flex().autodiff();
        device.seed(3);
        let logits =
            Tensor::<3>::random([4, 5, 6], Distribution::Normal(0.0, 1.0), &device).require_grad();
        let sample = straight_through_sample(unimix_log_probs(logits.clone(), 0.01));
        let values = sample
            .clone()
            .inner()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        for row in values.chunks(6) {
            assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-5);
            assert_eq!(row.iter().filter(|v| (**v - 1.0).abs() < 1e-5).count(), 1);
        }
        // A weighted sum of the sample must send gradient to the logits through the probs.
        let weights = Tensor::<3>::random([4, 5, 6], Distribution::Normal(0.0, 1.0), &device);
        let grads = (sample * weights).sum().backward();
        let g = logits.grad(&grads).unwrap();
        assert!(scalar(g.abs().sum().reshape([1])) > 0.0);
    }

    #[test]
    fn samples_follow_each_rows_probabilities() {
        let device = Device::flex();
        device.seed(11);
        // Row i puts all its mass on class i % 4, except the last row, which is uniform.
        let rows = 9;
        let mut p = vec![0f32; rows * 4];
        for i in 0..rows - 1 {
            p[i * 4 + i % 4] = 1.0;
        }
        p[(rows - 1) * 4..].fill(0.25);
        let probs = Tensor::<2>::from_data(burn::tensor::TensorData::new(p, [rows, 4]), &device);
        let mut uniform_hits = [0usize; 4];
        for _ in 0..400 {
            let s = sample_one_hot(probs.clone().log())
                .into_data()
                .try_to_vec::<f32>()
                .unwrap();
            for i in 0..rows - 1 {
                assert_eq!(
                    s[i * 4 + i % 4],
                    1.0,
                    "row {i} drew a class of zero probability"
                );
            }
            let last = &s[(rows - 1) * 4..];
            uniform_hits[last.iter().position(|&v| v == 1.0).unwrap()] += 1;
        }
        for h in uniform_hits {
            assert!((60..140).contains(&h), "uniform row: {uniform_hits:?}");
        }
    }

    /// burn's `categorical`, step for step, with given uniform draws `[rows, 1]`.
    fn burns_draw(log_probs: Tensor<2>, uniform: Tensor<2>) -> Tensor<2> {
        let [_, classes] = log_probs.dims();
        let probs = log_probs.exp();
        let cumsum = (probs.clone() / probs.sum_dim(1)).cumsum(1);
        let below = cumsum.lower(uniform).int().sum_dim(1).squeeze_dim::<1>(1);
        below
            .clamp(0, classes as i64 - 1)
            .one_hot::<2>(classes)
            .float()
    }

    #[test]
    fn the_fused_draw_counts_as_burns_categorical_does() {
        // The draws are given, not taken from the device's generator, which tests running at
        // the same time share.
        let (rows, classes) = (2048, 32);
        for device in [Device::flex(), Device::flex().autodiff()] {
            let logits = Tensor::<2>::from_data(
                TensorData::new(
                    (0..rows * classes)
                        .map(|i| ((i * 7919 % 1013) as f32 / 101.3 - 5.0) * 0.8)
                        .collect::<Vec<f32>>(),
                    [rows, classes],
                ),
                &device,
            );
            let log_probs = unimix_log_probs(logits, 0.01);
            let uniform = Tensor::<2>::from_data(
                TensorData::new(
                    (0..rows)
                        .map(|i| (i * 104_729 % 9973) as f32 / 9973.0)
                        .collect::<Vec<f32>>(),
                    [rows, 1],
                ),
                &device,
            );
            let fused =
                Tensor::<2>::from_dispatch(<Dispatch as FusedCategorical>::categorical_one_hot(
                    log_probs.clone().into_dispatch(),
                    uniform.clone().into_dispatch(),
                ));
            let (fused, burns) = (
                fused.into_data().try_to_vec::<f32>().unwrap(),
                burns_draw(log_probs, uniform)
                    .into_data()
                    .try_to_vec::<f32>()
                    .unwrap(),
            );
            let differ = fused
                .chunks(classes)
                .zip(burns.chunks(classes))
                .filter(|(a, b)| a != b)
                .count();
            assert_eq!(differ, 0, "{differ} of {rows} rows drew another class");
        }
    }

    #[test]
    fn off_the_graph_a_sample_is_exactly_one_hot() {
        let device = Device::flex();
        device.seed(4);
        let logits = Tensor::<3>::random([8, 4, 6], Distribution::Normal(0.0, 1.0), &device);
        let values = straight_through_sample(unimix_log_probs(logits, 0.01))
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        for row in values.chunks(6) {
            assert_eq!(row.iter().filter(|&&v| v == 1.0).count(), 1, "{row:?}");
            assert_eq!(row.iter().filter(|&&v| v == 0.0).count(), 5, "{row:?}");
        }
    }

    #[test]
    fn mode_picks_the_largest_class() {
        let device = Device::flex();
        let logits = Tensor::<2>::from_floats([[0.0, 3.0, 1.0], [5.0, 0.0, 1.0]], &device);
        let mode = mode_one_hot(logits);
        let expected = Tensor::<2>::from_floats([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]], &device);
        mode.into_data()
            .assert_approx_eq::<f32>(&expected.into_data(), Tolerance::absolute(1e-6));
    }

    #[test]
    fn kl_matches_hand_computation() {
        let device = Device::flex();
        let p = Tensor::<2>::from_floats([[0.5f32.ln(), 0.5f32.ln()]], &device);
        let q = Tensor::<2>::from_floats([[0.25f32.ln(), 0.75f32.ln()]], &device);
        let kl = scalar(categorical_kl(p, q).reshape([1]));
        let expected = 0.5 * (0.5f32 / 0.25).ln() + 0.5 * (0.5f32 / 0.75).ln();
        assert!((kl - expected).abs() < 1e-6, "{kl} vs {expected}");
    }

    #[test]
    fn free_bits_clamp_the_kl_at_one_per_object() {
        let device = Device::flex();
        // Object 0: identical distributions (KL 0, clipped to 1). Object 1: KL well above 1.
        let classes = 4;
        let uniform = (1.0f32 / classes as f32).ln();
        let peaked_p = [0.97f32, 0.01, 0.01, 0.01].map(f32::ln);
        let peaked_q = [0.01f32, 0.01, 0.01, 0.97].map(f32::ln);
        let mut p = Vec::new();
        let mut q = Vec::new();
        for _bt in 0..2 {
            p.extend([uniform; 4]);
            q.extend([uniform; 4]);
            p.extend(peaked_p);
            q.extend(peaked_q);
        }
        let p = Tensor::<1>::from_floats(p.as_slice(), &device).reshape([2, 1, 2, 1, classes]);
        let q = Tensor::<1>::from_floats(q.as_slice(), &device).reshape([2, 1, 2, 1, classes]);
        let kl1: f32 = peaked_p
            .iter()
            .zip(peaked_q.iter())
            .map(|(lp, lq)| lp.exp() * (lp - lq))
            .sum();
        assert!(kl1 > 1.0);
        let (loss, raw) = object_kl_loss(p.clone(), q.clone(), 1.0);
        let (loss, raw) = (scalar(loss), scalar(raw));
        assert!((raw - kl1 / 2.0).abs() < 1e-4, "raw {raw}");
        // Per-object clipping: (max(1, 0) + max(1, kl1)) / 2, not max(1, kl1 / 2).
        assert!((loss - (1.0 + kl1) / 2.0).abs() < 1e-4, "loss {loss}");

        // Both objects below the floor: the loss is exactly the floor and carries no gradient.
        let (loss, _) = object_kl_loss(q.clone(), q, 1.0);
        assert!((scalar(loss) - 1.0).abs() < 1e-6);

        let (vloss, vraw) = visual_kl_loss(
            p.reshape([2, 2, 1, classes]).slice([0..2, 0..1]),
            Tensor::<4>::full([2, 1, 1, classes], uniform, &device),
            1.0,
        );
        assert!(scalar(vraw) < 1e-6);
        assert!((scalar(vloss) - 1.0).abs() < 1e-6);
    }
}
