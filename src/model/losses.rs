//! Scalar transforms and losses: symlog/symexp, the symlog two-hot reward distribution, binary
//! cross-entropy with logits.

use super::kernels::activation::{log_softmax, softmax};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Int, Tensor};

/// `sign(x) * ln(1 + |x|)`.
pub fn symlog<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    x.clone().sign() * x.abs().log1p()
}

/// `sign(x) * (exp(|x|) - 1)`, the inverse of [`symlog`].
pub fn symexp<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    x.clone().sign() * x.abs().exp().sub_scalar(1.0)
}

/// A categorical distribution over evenly spaced bins in symlog space, read out as
/// `symexp(softmax(logits) . bins)` and trained with a two-hot target.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TwoHot {
    /// Number of bins.
    pub num_bins: usize,
    /// Lowest bin, in symlog space.
    pub low: f32,
    /// Highest bin, in symlog space.
    pub high: f32,
}

impl TwoHot {
    /// Bins `low, ..., high` (inclusive), `num_bins` of them.
    pub fn new(num_bins: usize, low: f32, high: f32) -> Self {
        assert!(
            num_bins >= 2 && high > low,
            "two-hot needs >= 2 bins over a non-empty range"
        );
        Self {
            num_bins,
            low,
            high,
        }
    }

    /// Distance between neighbouring bins.
    pub fn bin_width(&self) -> f32 {
        (self.high - self.low) / (self.num_bins - 1) as f32
    }

    /// The bin centres.
    ///
    /// # Shapes
    /// - output: `[num_bins]`
    pub fn bins(&self, device: &Device) -> Tensor<1> {
        let values: Vec<f32> = (0..self.num_bins)
            .map(|i| self.low + i as f32 * self.bin_width())
            .collect();
        Tensor::from_floats(values.as_slice(), device)
    }

    /// Two-hot targets: `symlog(value)` clamped to the bin range and split between the two bins
    /// around it in proportion to closeness (all on one bin when it falls on a centre).
    ///
    /// # Shapes
    /// - `values`: `[n]`
    /// - output: `[n, num_bins]`
    pub fn encode(&self, values: Tensor<1>) -> Tensor<2> {
        let x = symlog(values.detach()).clamp(self.low, self.high);
        let position = x.sub_scalar(self.low).div_scalar(self.bin_width());
        let lower = position
            .clone()
            .floor()
            .clamp(0.0, (self.num_bins - 2) as f32);
        let upper_weight = (position - lower.clone())
            .clamp(0.0, 1.0)
            .unsqueeze_dim::<2>(1);
        let index: Tensor<1, Int> = lower.int();
        let lower_hot: Tensor<2> = index.clone().one_hot::<2>(self.num_bins).float();
        let upper_hot: Tensor<2> = index.add_scalar(1).one_hot::<2>(self.num_bins).float();
        lower_hot * upper_weight.clone().neg().add_scalar(1.0) + upper_hot * upper_weight
    }

    /// Expected value of the distribution, mapped back with symexp.
    ///
    /// # Shapes
    /// - `logits`: `[n, num_bins]`
    /// - output: `[n]`
    pub fn decode(&self, logits: Tensor<2>) -> Tensor<1> {
        let [n, bins] = logits.dims();
        assert_eq!(
            bins, self.num_bins,
            "two-hot logits have {bins} bins, expected {}",
            self.num_bins
        );
        let bins = self.bins(&logits.device()).reshape([self.num_bins, 1]);
        symexp(softmax(logits).matmul(bins).reshape([n]))
    }

    /// Mean cross-entropy between the two-hot targets of `values` and `logits`.
    ///
    /// # Shapes
    /// - `logits`: `[n, num_bins]`
    /// - `values`: `[n]`
    /// - output: `[1]`
    pub fn loss(&self, logits: Tensor<2>, values: Tensor<1>) -> Tensor<1> {
        let [n, bins] = logits.dims();
        assert_eq!(
            bins, self.num_bins,
            "two-hot logits have {bins} bins, expected {}",
            self.num_bins
        );
        assert_eq!(
            values.dims(),
            [n],
            "two-hot targets must be one per logit row"
        );
        let target = self.encode(values);
        (target * log_softmax(logits))
            .sum_dim(1)
            .neg()
            .mean()
            .reshape([1])
    }
}

/// Mean binary cross-entropy of `logits` against 0/1 `targets`, in the overflow-free form
/// `max(x, 0) - x * y + ln(1 + exp(-|x|))`.
///
/// # Shapes
/// - `logits`, `targets`: `[n]`
/// - output: `[1]`
pub fn binary_cross_entropy_with_logits(logits: Tensor<1>, targets: Tensor<1>) -> Tensor<1> {
    assert_eq!(
        logits.dims(),
        targets.dims(),
        "BCE logits and targets differ in shape"
    );
    let loss = relu(logits.clone()) - logits.clone() * targets + logits.abs().neg().exp().log1p();
    loss.mean().reshape([1])
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Tolerance;

    fn vec1(t: Tensor<1>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    #[test]
    fn symlog_symexp_round_trip() {
        let device = Device::flex();
        let x = Tensor::<1>::from_floats([-1000.0, -3.5, -0.01, 0.0, 0.2, 7.0, 12345.0], &device);
        let back = symexp(symlog(x.clone()));
        back.into_data()
            .assert_approx_eq::<f32>(&x.clone().into_data(), Tolerance::relative(1e-4));
        let s = vec1(symlog(x));
        assert!((s[5] - 8.0f32.ln()).abs() < 1e-6);
        assert!((s[1] + 4.5f32.ln()).abs() < 1e-6);
        assert_eq!(s[3], 0.0);
    }

    #[test]
    fn two_hot_encode_decode_round_trip() {
        let device = Device::flex();
        let two_hot = TwoHot::new(255, -20.0, 20.0);
        let values =
            Tensor::<1>::from_floats([-250.0, -1.0, 0.0, 0.37, 1.0, 13.0, 4000.0], &device);
        let target = two_hot.encode(values.clone());
        let rows = target.clone().into_data().try_to_vec::<f32>().unwrap();
        for row in rows.chunks(255) {
            assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-5);
            assert!(row.iter().filter(|w| **w > 0.0).count() <= 2);
        }
        // Logits equal to log of the two-hot target decode to the encoded value exactly.
        let logits = target.clamp_min(1e-30).log();
        let decoded = two_hot.decode(logits);
        decoded
            .into_data()
            .assert_approx_eq::<f32>(&values.into_data(), Tolerance::relative(1e-3));
    }

    #[test]
    fn two_hot_loss_matches_hand_computed_values() {
        let device = Device::flex();
        // Bins -2, -1, 0, 1, 2 (width 1).
        let two_hot = TwoHot::new(5, -2.0, 2.0);
        // symlog(e^0.25 - 1) = 0.25: weight 0.75 on bin 0 and 0.25 on bin 1 (indices 2 and 3).
        let value = 0.25f32.exp() - 1.0;
        let target = vec1(
            two_hot
                .encode(Tensor::from_floats([value], &device))
                .reshape([5]),
        );
        let expected = [0.0, 0.0, 0.75, 0.25, 0.0];
        for (t, e) in target.iter().zip(expected) {
            assert!((t - e).abs() < 1e-5, "{target:?}");
        }
        // Uniform logits: the loss is ln 5 whatever the target.
        let loss = vec1(two_hot.loss(
            Tensor::zeros([1, 5], &device),
            Tensor::from_floats([value], &device),
        ));
        assert!((loss[0] - 5.0f32.ln()).abs() < 1e-5);
        // Logits [0, 1, 2, 3, 4]: log-softmax_i = i - ln(sum e^j); loss = -(0.75 ls_2 + 0.25 ls_3).
        let lse = (0..5).map(|j| (j as f32).exp()).sum::<f32>().ln();
        let hand = -(0.75 * (2.0 - lse) + 0.25 * (3.0 - lse));
        let logits = Tensor::<2>::from_floats([[0.0, 1.0, 2.0, 3.0, 4.0]], &device);
        let loss = vec1(two_hot.loss(logits, Tensor::from_floats([value], &device)));
        assert!((loss[0] - hand).abs() < 1e-5, "{} vs {hand}", loss[0]);
        // Out of range clamps to the last bin: target one-hot on bin 4, loss = -(4 - lse).
        let logits = Tensor::<2>::from_floats([[0.0, 1.0, 2.0, 3.0, 4.0]], &device);
        let loss = vec1(two_hot.loss(logits, Tensor::from_floats([1e6], &device)));
        assert!((loss[0] - (lse - 4.0)).abs() < 1e-5);
    }

    #[test]
    fn bce_with_logits_matches_hand_computation() {
        let device = Device::flex();
        let logits = Tensor::<1>::from_floats([2.0, -1.0, 0.0, 50.0], &device);
        let targets = Tensor::<1>::from_floats([1.0, 1.0, 0.0, 0.0], &device);
        let sig = |x: f32| 1.0 / (1.0 + (-x).exp());
        let hand = (-(sig(2.0)).ln() - sig(-1.0).ln() - (1.0 - sig(0.0)).ln() + 50.0) / 4.0;
        let loss = vec1(binary_cross_entropy_with_logits(logits, targets))[0];
        assert!((loss - hand).abs() < 1e-4, "{loss} vs {hand}");
    }
}
