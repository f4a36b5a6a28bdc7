//! λ-returns and the percentile return normaliser of DreamerV3.

use burn::tensor::Tensor;

/// λ-returns over an imagined trajectory:
/// `R_t = r_t + γ c_t ((1 - λ) v_{t+1} + λ R_{t+1})`, `R_H = v_H` (bootstrap from the critic at
/// the horizon). `c_t` is 1 where step `t` continues and 0 where it terminates.
///
/// (The STORM reference bootstraps with `v_t` instead of `v_{t+1}`; this is DreamerV3's form,
/// where each step's return only uses values of later states.)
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
        let blend = col(&values, t + 1).mul_scalar(1.0 - lambda) + next.mul_scalar(lambda);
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
    /// EMAs of the low and high percentiles; `None` until the first update.
    pub low: Option<f32>,
    pub high: Option<f32>,
}

impl ReturnNormalizer {
    pub fn new(decay: f32, low_q: f32, high_q: f32) -> Self {
        Self {
            decay,
            low_q,
            high_q,
            low: None,
            high: None,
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
        let (lo, hi) = (percentile(&v, self.low_q), percentile(&v, self.high_q));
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

/// Linear-interpolated quantile `q` of sorted values (numpy's default method).
fn percentile(sorted: &[f32], q: f32) -> f32 {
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
        );
        // R_1 = 2 + 0 = 2; R_0 = 1 + 0.5 * (0.5 * 8 + 0.5 * 2) = 3.5
        assert_eq!(r.into_data().try_to_vec::<f32>().unwrap(), [3.5, 2.0]);

        // lambda = 1, no termination: discounted reward sum plus discounted bootstrap.
        let r = lambda_return(
            t2(vec![1.0, 1.0, 1.0], [1, 3]),
            t2(vec![1.0; 3], [1, 3]),
            t2(vec![0.0, 0.0, 0.0, 10.0], [1, 4]),
            0.9,
            1.0,
        );
        let got = r.into_data().try_to_vec::<f32>().unwrap();
        let want = [1.0 + 0.9 + 0.81 + 7.29, 1.0 + 0.9 + 8.1, 1.0 + 9.0];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-5, "{got:?}");
        }
    }

    #[test]
    fn normalizer_ema_and_floor() {
        let mut n = ReturnNormalizer::new(0.99, 0.05, 0.95);
        let returns: Vec<f32> = (0..=100).map(|i| i as f32).collect();
        let s = n.update(&t2(returns, [1, 101]));
        assert!((s - 90.0).abs() < 1e-4, "{s}");
        // A batch of constant returns moves the EMAs by 1%.
        let s = n.update(&t2(vec![0.0; 10], [1, 10]));
        assert!((n.low.unwrap() - 4.95).abs() < 1e-4);
        assert!((n.high.unwrap() - 94.05).abs() < 1e-3);
        assert!((s - 89.1).abs() < 1e-3, "{s}");
        let mut small = ReturnNormalizer::new(0.99, 0.05, 0.95);
        assert_eq!(small.update(&t2(vec![0.1, 0.2], [1, 2])), 1.0);
    }
}
