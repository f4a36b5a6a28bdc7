//! Action distributions over actor logits: a categorical over a discrete action set (Atari),
//! or independent keys (Hollow Knight's W A S D J K L I), whose entropy is the sum of the keys'
//! entropies: each key a categorical over (up, down) from two logits, as the reference's
//! `[2] * keys` action dimensions are ([`PolicyKind::KeyPairs`]), or a Bernoulli from one logit
//! ([`PolicyKind::MultiBinary`]).

use crate::model::kernels::activation::{log_softmax, softmax};
use burn::tensor::activation::log_sigmoid;
use burn::tensor::{Distribution, Int, Tensor};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Which distribution the actor's logits parameterise.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum PolicyKind {
    /// One of `n` actions.
    Categorical(usize),
    /// `n` independent keys, each a Bernoulli from one logit, `sigmoid(x)` down.
    MultiBinary(usize),
    /// `n` independent keys, each a categorical over (up, down) from a pair of logits: logits
    /// `2i` and `2i + 1` are key `i`'s.
    KeyPairs(usize),
}

/// How the actor reads held keys (`agent.key_policy`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KeyPolicy {
    /// Two logits per key, a softmax over (up, down): the reference's.
    #[default]
    Pairs,
    /// One logit per key, a sigmoid (octorm's first policy).
    Independent,
}

impl PolicyKind {
    /// Logits the actor outputs.
    pub fn num_logits(&self) -> usize {
        match *self {
            PolicyKind::Categorical(n) | PolicyKind::MultiBinary(n) => n,
            PolicyKind::KeyPairs(keys) => 2 * keys,
        }
    }

    /// Keys of a multi-binary policy (0 for the categorical).
    pub fn keys(&self) -> usize {
        match *self {
            PolicyKind::Categorical(_) => 0,
            PolicyKind::MultiBinary(keys) | PolicyKind::KeyPairs(keys) => keys,
        }
    }

    /// Log-probabilities of each key's (up, down) pair: `[n, keys, 2]`.
    fn pair_log_probs(logits: Tensor<2>, keys: usize) -> Tensor<3> {
        let [n, _] = logits.dims();
        log_softmax(logits.reshape([n, keys, 2]))
    }

    /// Log-probability of `actions` under `logits`.
    ///
    /// # Shapes
    /// - `logits`: `[n, num_logits]`
    /// - `actions`: any shape with `n` (Categorical) or `n * keys` (MultiBinary, 0/1) elements
    /// - output: `[n]`
    pub fn log_prob(&self, logits: Tensor<2>, actions: Tensor<2, Int>, n: usize) -> Tensor<1> {
        match *self {
            PolicyKind::Categorical(_) => log_softmax(logits)
                .gather(1, actions.reshape([n, 1]))
                .reshape([n]),
            PolicyKind::MultiBinary(keys) => {
                let a = actions.reshape([n, keys]).float();
                // log p = a log σ(x) + (1 - a) log σ(-x)
                let lp = a.clone() * log_sigmoid(logits.clone())
                    + (a.neg() + 1.0) * log_sigmoid(logits.neg());
                lp.sum_dim(1).reshape([n])
            }
            PolicyKind::KeyPairs(keys) => Self::pair_log_probs(logits, keys)
                .gather(2, actions.reshape([n, keys, 1]))
                .sum_dim(1)
                .reshape([n]),
        }
    }

    /// Entropy of the distribution at each row.
    ///
    /// # Shapes
    /// - `logits`: `[n, num_logits]`
    /// - output: `[n]`
    pub fn entropy(&self, logits: Tensor<2>) -> Tensor<1> {
        let [n, _] = logits.dims();
        match *self {
            PolicyKind::Categorical(_) => {
                let logp = log_softmax(logits);
                (logp.clone().exp() * logp).sum_dim(1).neg().reshape([n])
            }
            PolicyKind::MultiBinary(_) => {
                let lp = log_sigmoid(logits.clone());
                let lq = log_sigmoid(logits.neg());
                (lp.clone().exp() * lp + lq.clone().exp() * lq)
                    .sum_dim(1)
                    .neg()
                    .reshape([n])
            }
            PolicyKind::KeyPairs(keys) => {
                let lp = Self::pair_log_probs(logits, keys);
                (lp.clone().exp() * lp)
                    .reshape([n, 2 * keys])
                    .sum_dim(1)
                    .neg()
                    .reshape([n])
            }
        }
    }

    /// Samples actions on the device: Gumbel-max for the categorical, a uniform threshold per
    /// key for the keys (down where the uniform falls above the key's up probability).
    ///
    /// # Shapes
    /// - `logits`: `[n, num_logits]`
    /// - output: `[n]` (Categorical) or `[n, keys]` (MultiBinary), flattened to `[n, 1]` /
    ///   `[n, keys]`
    pub fn sample(&self, logits: Tensor<2>) -> Tensor<2, Int> {
        let [n, k] = logits.dims();
        let device = logits.device();
        if let Some(given) = self.sample_given(logits.clone()) {
            return given;
        }
        let u = Tensor::<2>::random([n, k], Distribution::Uniform(1e-6, 1.0 - 1e-6), &device);
        match *self {
            PolicyKind::Categorical(_) => {
                let gumbel = u.log().neg().log().neg();
                (logits + gumbel).argmax(1)
            }
            PolicyKind::MultiBinary(_) => {
                let p = burn::tensor::activation::sigmoid(logits);
                u.lower(p).int()
            }
            PolicyKind::KeyPairs(keys) => {
                let up = Self::pair_log_probs(logits, keys)
                    .slice([0..n, 0..keys, 0..1])
                    .exp()
                    .reshape([n, keys]);
                u.slice([0..n, 0..keys]).greater(up).int()
            }
        }
    }

    /// [`sample`](Self::sample) by inverse CDF from given draws ([`crate::model::draws`]), one
    /// uniform per action dimension (one for the categorical, one per key), if draws are given.
    fn sample_given(&self, logits: Tensor<2>) -> Option<Tensor<2, Int>> {
        let [n, k] = logits.dims();
        let dims = match *self {
            PolicyKind::Categorical(_) => 1,
            PolicyKind::MultiBinary(keys) | PolicyKind::KeyPairs(keys) => keys,
        };
        let uniforms = crate::model::draws::take(n * dims, "an action sample")?;
        let device = logits.device();
        let probs = match *self {
            // Per key, the two classes (up, down) in the reference's order.
            PolicyKind::MultiBinary(_) => {
                let p = burn::tensor::activation::sigmoid(logits);
                Tensor::stack::<3>(vec![p.clone().neg().add_scalar(1.0), p], 2).reshape([n * k, 2])
            }
            PolicyKind::KeyPairs(keys) => Self::pair_log_probs(logits, keys)
                .exp()
                .reshape([n * keys, 2]),
            PolicyKind::Categorical(_) => burn::tensor::activation::softmax(logits, 1),
        };
        let classes = probs.dims()[1];
        let probs = probs
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .expect("f32 probabilities");
        let picked: Vec<i64> = crate::model::draws::inverse_cdf(&probs, classes, &uniforms)
            .into_iter()
            .map(|c| c as i64)
            .collect();
        let shape = match *self {
            PolicyKind::Categorical(_) => [n, 1],
            PolicyKind::MultiBinary(keys) | PolicyKind::KeyPairs(keys) => [n, keys],
        };
        Some(Tensor::from_data(
            burn::tensor::TensorData::new(picked, shape),
            &device,
        ))
    }

    /// Samples one action on the host from one row of logits (acting in the environment);
    /// `greedy` takes the mode. Returns the action index (Categorical) or a key bitmask.
    pub fn sample_host(&self, logits: &[f32], greedy: bool, rng: &mut impl Rng) -> u64 {
        match *self {
            PolicyKind::Categorical(_) => {
                if greedy {
                    return argmax(logits) as u64;
                }
                let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let w: Vec<f64> = logits.iter().map(|&l| f64::from(l - max).exp()).collect();
                let mut u = rng.random::<f64>() * w.iter().sum::<f64>();
                for (i, wi) in w.iter().enumerate() {
                    u -= wi;
                    if u < 0.0 {
                        return i as u64;
                    }
                }
                (w.len() - 1) as u64
            }
            PolicyKind::MultiBinary(_) => {
                let mut mask = 0u64;
                for (i, &l) in logits.iter().enumerate() {
                    let p = 1.0 / (1.0 + (-f64::from(l)).exp());
                    let on = if greedy {
                        p > 0.5
                    } else {
                        rng.random::<f64>() < p
                    };
                    mask |= u64::from(on) << i;
                }
                mask
            }
            PolicyKind::KeyPairs(_) => {
                let mut mask = 0u64;
                for (i, pair) in logits.chunks_exact(2).enumerate() {
                    let (up, down) = (f64::from(pair[0]), f64::from(pair[1]));
                    // The mode as torch's argmax takes it: up on a tie.
                    let on = if greedy {
                        down > up
                    } else {
                        rng.random::<f64>() < 1.0 / (1.0 + (up - down).exp())
                    };
                    mask |= u64::from(on) << i;
                }
                mask
            }
        }
    }

    /// Action probabilities (Categorical) or each key's probability of being down.
    pub fn probs(&self, logits: Tensor<2>) -> Tensor<2> {
        match *self {
            PolicyKind::Categorical(_) => softmax(logits),
            PolicyKind::MultiBinary(_) => burn::tensor::activation::sigmoid(logits),
            PolicyKind::KeyPairs(keys) => {
                let [n, _] = logits.dims();
                Self::pair_log_probs(logits, keys)
                    .slice([0..n, 0..keys, 1..2])
                    .exp()
                    .reshape([n, keys])
            }
        }
    }
}

fn argmax(v: &[f32]) -> usize {
    v.iter()
        .enumerate()
        .fold((0, f32::NEG_INFINITY), |best, (i, &x)| {
            if x > best.1 { (i, x) } else { best }
        })
        .0
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, TensorData};
    use rand::SeedableRng;

    fn close(a: Tensor<1>, b: &[f32]) {
        let a = a.into_data().try_to_vec::<f32>().unwrap();
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() < 1e-5, "{a:?} vs {b:?}");
        }
    }

    #[test]
    fn multi_binary_log_prob_and_entropy_by_hand() {
        let device = Device::flex();
        // Two keys with p = σ(0) = 0.5 and σ(ln 3) = 0.75.
        let logits = Tensor::<2>::from_data(TensorData::new(vec![0.0, 3f32.ln()], [1, 2]), &device);
        let pk = PolicyKind::MultiBinary(2);
        let on_off = Tensor::<2, Int>::from_data(TensorData::new(vec![1i64, 0], [1, 2]), &device);
        close(
            pk.log_prob(logits.clone(), on_off, 1),
            &[(0.5f32 * 0.25).ln()],
        );
        let h = |p: f32| -(p * p.ln() + (1.0 - p) * (1.0 - p).ln());
        close(pk.entropy(logits), &[h(0.5) + h(0.75)]);
    }

    #[test]
    fn key_pairs_log_prob_entropy_and_sampling_by_hand() {
        let device = Device::flex();
        // Two keys: (0, 0) gives down with 0.5; (0, ln 3) gives down with 0.75.
        let row = [0.0f32, 0.0, 0.0, 3f32.ln()];
        let logits = Tensor::<2>::from_data(TensorData::new(row.to_vec(), [1, 4]), &device);
        let pk = PolicyKind::KeyPairs(2);
        assert_eq!(pk.num_logits(), 4);
        let on_off = Tensor::<2, Int>::from_data(TensorData::new(vec![1i64, 0], [1, 2]), &device);
        close(
            pk.log_prob(logits.clone(), on_off, 1),
            &[(0.5f32 * 0.25).ln()],
        );
        let h = |p: f32| -(p * p.ln() + (1.0 - p) * (1.0 - p).ln());
        close(pk.entropy(logits.clone()), &[h(0.5) + h(0.75)]);
        let p: Vec<f32> = pk.probs(logits).into_data().try_to_vec().unwrap();
        assert!(
            (p[0] - 0.5).abs() < 1e-6 && (p[1] - 0.75).abs() < 1e-6,
            "{p:?}"
        );
        // The same as one logit per key at the pairs' differences.
        let one = Tensor::<2>::from_data(TensorData::new(vec![0.0f32, 3f32.ln()], [1, 2]), &device);
        let on_off = Tensor::<2, Int>::from_data(TensorData::new(vec![1i64, 0], [1, 2]), &device);
        close(
            PolicyKind::MultiBinary(2).log_prob(one, on_off, 1),
            &[(0.5f32 * 0.25).ln()],
        );
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let down = (0..4000)
            .filter(|_| pk.sample_host(&row, false, &mut rng) & 0b10 != 0)
            .count();
        assert!((down as f64 / 4000.0 - 0.75).abs() < 0.03, "{down}");
        // The mode: key 1 down; key 0 ties and stays up, as torch's argmax picks the first.
        assert_eq!(pk.sample_host(&row, true, &mut rng), 0b10);
        let many = Tensor::<2>::from_data(TensorData::new(row.repeat(4000), [4000, 4]), &device);
        let keys: Vec<i64> = pk
            .sample(many)
            .into_data()
            .convert::<i64>()
            .try_to_vec()
            .unwrap();
        let key1 = keys.iter().skip(1).step_by(2).filter(|&&k| k == 1).count();
        assert!((key1 as f64 / 4000.0 - 0.75).abs() < 0.03, "{key1}");
    }

    #[test]
    fn categorical_log_prob_and_entropy_by_hand() {
        let device = Device::flex();
        let logits = Tensor::<2>::from_data(
            TensorData::new(vec![0.0, 0.0, 2f32.ln(), 0.0, 0.0, 0.0], [2, 3]),
            &device,
        );
        let pk = PolicyKind::Categorical(3);
        let a = Tensor::<2, Int>::from_data(TensorData::new(vec![2i64, 0], [2, 1]), &device);
        close(
            pk.log_prob(logits.clone(), a, 2),
            &[0.5f32.ln(), (1.0f32 / 3.0).ln()],
        );
        let h1 = -(2.0 * 0.25 * 0.25f32.ln() + 0.5 * 0.5f32.ln());
        close(pk.entropy(logits), &[h1, 3f32.ln()]);
    }

    #[test]
    fn sampling_follows_the_probabilities() {
        let device = Device::flex();
        let logits = Tensor::<2>::from_data(
            TensorData::new([0.0f32, 3f32.ln()].repeat(4000), [4000, 2]),
            &device,
        );
        let a: Vec<i64> = PolicyKind::Categorical(2)
            .sample(logits)
            .into_data()
            .convert::<i64>()
            .try_to_vec()
            .unwrap();
        let ones = a.iter().filter(|&&x| x == 1).count() as f64 / 4000.0;
        assert!((ones - 0.75).abs() < 0.03, "{ones}");

        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let pk = PolicyKind::Categorical(2);
        let n = (0..4000)
            .filter(|_| pk.sample_host(&[0.0, 3f32.ln()], false, &mut rng) == 1)
            .count();
        assert!((n as f64 / 4000.0 - 0.75).abs() < 0.03);
        assert_eq!(pk.sample_host(&[0.0, 3f32.ln()], true, &mut rng), 1);
        let mb = PolicyKind::MultiBinary(3);
        assert_eq!(mb.sample_host(&[5.0, -5.0, 5.0], true, &mut rng), 0b101);
    }
}
