//! λ-returns and the percentile return normaliser of DreamerV3.

use burn::tensor::Tensor;
use serde::{Deserialize, Serialize};

/// Which value a λ-return step blends with the next return (`agent.lambda_bootstrap`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LambdaBootstrap {
    /// `v_t`, the value of the step's own state: what the OC-STORM (and STORM) reference
    /// computes, the code behind the paper's scores.
    #[default]
    Current,
    /// `v_{t+1}`, the value of the next state: DreamerV3's equation, which the paper cites.
    Next,
}

/// Where the return normaliser's percentile EMAs start (`agent.return_norm_start`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NormStart {
    /// At 0, as the reference's `EMAScalar`: the scale stays at its floor of 1 until the EMAs
    /// have grown apart.
    #[default]
    Zero,
    /// At the first batch's percentiles.
    FirstBatch,
}

/// How the return normaliser reads a percentile of a batch's returns
/// (`agent.return_percentile`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ReturnPercentile {
    /// The `k`-th smallest return with `k = floor(q n)` (at least the smallest): the reference's
    /// `torch.kthvalue(returns, int(q * n))`.
    #[default]
    KthValue,
    /// Linear interpolation between the two nearest ranks: DreamerV3's `jnp.percentile`
    /// (numpy's default method).
    Linear,
}

/// λ-returns over an imagined trajectory:
/// `R_t = r_t + γ c_t ((1 - λ) v + λ R_{t+1})`, `R_H = v_H` (bootstrap from the critic at the
/// horizon), with `v = v_t` ([`LambdaBootstrap::Current`], the reference) or `v_{t+1}`
/// ([`LambdaBootstrap::Next`], DreamerV3). `c_t` is 1 where step `t` continues and 0 where it
/// terminates.
///
/// # Shapes
/// - `rewards`, `continues`: `[batch, horizon]`
/// - `values`: `[batch, horizon + 1]`
/// - output: `[batch, horizon]`
pub fn lambda_return(
    rewards: Tensor<2>,
    continues: Tensor<2>,
    values: Tensor<2>,
    gamma: f32,
    lambda: f32,
    bootstrap: LambdaBootstrap,
) -> Tensor<2> {
    let [b, h] = rewards.dims();
    assert_eq!(continues.dims(), [b, h], "continues must match rewards");
    assert_eq!(
        values.dims(),
        [b, h + 1],
        "values need one more step than rewards"
    );
    let col = |x: &Tensor<2>, t: usize| x.clone().slice([0..b, t..t + 1]);
    let mut next = col(&values, h);
    let mut out = Vec::with_capacity(h);
    for t in (0..h).rev() {
        let discount = col(&continues, t).mul_scalar(gamma);
        let v = match bootstrap {
            LambdaBootstrap::Current => t,
            LambdaBootstrap::Next => t + 1,
        };
        let blend = col(&values, v).mul_scalar(1.0 - lambda) + next.mul_scalar(lambda);
        next = col(&rewards, t) + discount * blend;
        out.push(next.clone());
    }
    out.reverse();
    Tensor::cat(out, 1)
}

/// Keeps exponential moving averages of the 5th and 95th percentiles of λ-returns; advantages
/// are divided by `max(1, high - low)`, so small returns are not blown up.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ReturnNormalizer {
    decay: f32,
    low_q: f32,
    high_q: f32,
    /// Normalisers in checkpoints from before this option interpolated.
    #[serde(default = "legacy_percentile")]
    method: ReturnPercentile,
    /// EMAs of the low and high percentiles; `None` until the first update sets them to its
    /// percentiles ([`NormStart::FirstBatch`]), 0 from the start with [`NormStart::Zero`].
    pub low: Option<f32>,
    pub high: Option<f32>,
}

fn legacy_percentile() -> ReturnPercentile {
    ReturnPercentile::Linear
}

impl ReturnNormalizer {
    pub fn new(
        decay: f32,
        low_q: f32,
        high_q: f32,
        start: NormStart,
        method: ReturnPercentile,
    ) -> Self {
        let zero = (start == NormStart::Zero).then_some(0.0);
        Self {
            decay,
            low_q,
            high_q,
            method,
            low: zero,
            high: zero,
        }
    }

    /// Folds a batch of returns into the EMAs and returns the scale to divide advantages by.
    pub fn update<const D: usize>(&mut self, returns: &Tensor<D>) -> f32 {
        let mut v = returns
            .clone()
            .detach()
            .into_data()
            .convert::<f32>()
            .try_to_vec::<f32>()
            .expect("f32 returns");
        v.retain(|x| x.is_finite());
        if v.is_empty() {
            return self.scale();
        }
        v.sort_by(f32::total_cmp);
        let (lo, hi) = (
            percentile(&v, self.low_q, self.method),
            percentile(&v, self.high_q, self.method),
        );
        let d = self.decay;
        self.low = Some(self.low.map_or(lo, |x| d * x + (1.0 - d) * lo));
        self.high = Some(self.high.map_or(hi, |x| d * x + (1.0 - d) * hi));
        self.scale()
    }

    /// `max(1, EMA(high) - EMA(low))`.
    pub fn scale(&self) -> f32 {
        match (self.low, self.high) {
            (Some(lo), Some(hi)) => (hi - lo).max(1.0),
            _ => 1.0,
        }
    }
}

/// The quantile `q` of sorted values, read as `method` says.
fn percentile(sorted: &[f32], q: f32, method: ReturnPercentile) -> f32 {
    if method == ReturnPercentile::KthValue {
        // `int(q * n)` in the reference is a Python float (double) product: q's shortest
        // decimal (0.95, not the f32 0.949999988) times n in f64, or 0.95 x 40 would give 37.
        let q = format!("{q}").parse::<f64>().unwrap_or(q as f64);
        let k = (q * sorted.len() as f64).floor() as usize;
        return sorted[k.clamp(1, sorted.len()) - 1];
    }
    let pos = q * (sorted.len() - 1) as f32;
    let (i, frac) = (pos.floor() as usize, pos.fract());
    let j = (i + 1).min(sorted.len() - 1);
    sorted[i] * (1.0 - frac) + sorted[j] * frac
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, TensorData};

    fn t2(v: Vec<f32>, shape: [usize; 2]) -> Tensor<2> {
        Tensor::from_data(TensorData::new(v, shape), &Device::flex())
    }

    #[test]
    fn lambda_return_by_hand() {
        // gamma 0.5, lambda 0.5; rewards 1, 2; values 4, 8, 16; second step terminates.
        let r = lambda_return(
            t2(vec![1.0, 2.0], [1, 2]),
            t2(vec![1.0, 0.0], [1, 2]),
            t2(vec![4.0, 8.0, 16.0], [1, 3]),
            0.5,
            0.5,
            LambdaBootstrap::Next,
        );
        // R_1 = 2 + 0 = 2; R_0 = 1 + 0.5 * (0.5 * 8 + 0.5 * 2) = 3.5
        assert_eq!(r.into_data().try_to_vec::<f32>().unwrap(), [3.5, 2.0]);
        // The reference's form blends the step's own value: R_0 = 1 + 0.5 * (0.5 * 4 + 0.5 * 2).
        let r = lambda_return(
            t2(vec![1.0, 2.0], [1, 2]),
            t2(vec![1.0, 0.0], [1, 2]),
            t2(vec![4.0, 8.0, 16.0], [1, 3]),
            0.5,
            0.5,
            LambdaBootstrap::Current,
        );
        assert_eq!(r.into_data().try_to_vec::<f32>().unwrap(), [2.5, 2.0]);

        // lambda = 1, no termination: discounted reward sum plus discounted bootstrap.
        let r = lambda_return(
            t2(vec![1.0, 1.0, 1.0], [1, 3]),
            t2(vec![1.0; 3], [1, 3]),
            t2(vec![0.0, 0.0, 0.0, 10.0], [1, 4]),
            0.9,
            1.0,
            LambdaBootstrap::Current,
        );
        let got = r.into_data().try_to_vec::<f32>().unwrap();
        let want = [1.0 + 0.9 + 0.81 + 7.29, 1.0 + 0.9 + 8.1, 1.0 + 9.0];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-5, "{got:?}");
        }
    }

    #[test]
    fn the_reference_percentile_is_the_kth_smallest_with_k_floor_q_n() {
        let sorted: Vec<f32> = (1..=40).map(|i| i as f32).collect();
        // torch.kthvalue(x, int(0.05 * 40)) = the 2nd smallest; int(0.95 * 40) = 38.
        assert_eq!(percentile(&sorted, 0.05, ReturnPercentile::KthValue), 2.0);
        assert_eq!(percentile(&sorted, 0.95, ReturnPercentile::KthValue), 38.0);
        // numpy: 0.05 x 39 = 1.95 -> between the 2nd and 3rd.
        assert!((percentile(&sorted, 0.05, ReturnPercentile::Linear) - 2.95).abs() < 1e-5);
        // Too few returns for int(q n) >= 1 (where the reference fails): the smallest.
        assert_eq!(
            percentile(&sorted[..5], 0.05, ReturnPercentile::KthValue),
            1.0
        );
    }

    #[test]
    fn normalizer_ema_and_floor() {
        let mut n = ReturnNormalizer::new(
            0.99,
            0.05,
            0.95,
            NormStart::FirstBatch,
            ReturnPercentile::Linear,
        );
        let returns: Vec<f32> = (0..=100).map(|i| i as f32).collect();
        let s = n.update(&t2(returns, [1, 101]));
        assert!((s - 90.0).abs() < 1e-4, "{s}");
        // A batch of constant returns moves the EMAs by 1%.
        let s = n.update(&t2(vec![0.0; 10], [1, 10]));
        assert!((n.low.unwrap() - 4.95).abs() < 1e-4);
        assert!((n.high.unwrap() - 94.05).abs() < 1e-3);
        assert!((s - 89.1).abs() < 1e-3, "{s}");
        let mut small = ReturnNormalizer::new(
            0.99,
            0.05,
            0.95,
            NormStart::FirstBatch,
            ReturnPercentile::Linear,
        );
        assert_eq!(small.update(&t2(vec![0.1, 0.2], [1, 2])), 1.0);
    }

    #[test]
    fn normalizer_from_zero_grows_slowly() {
        // The reference's start: EMAs at 0, so the first batch moves them by 1% only.
        let mut n =
            ReturnNormalizer::new(0.99, 0.05, 0.95, NormStart::Zero, ReturnPercentile::Linear);
        assert_eq!(n.scale(), 1.0);
        let returns: Vec<f32> = (0..=100).map(|i| i as f32).collect();
        assert_eq!(n.update(&t2(returns.clone(), [1, 101])), 1.0);
        assert!((n.low.unwrap() - 0.05).abs() < 1e-6);
        assert!((n.high.unwrap() - 0.95).abs() < 1e-6);
        // After enough batches it approaches the spread (95 - 5 = 90).
        let mut s = 0.0;
        for _ in 0..1000 {
            s = n.update(&t2(returns.clone(), [1, 101]));
        }
        assert!((s - 90.0).abs() < 0.01, "{s}");
    }
}
