//! Given random draws: the uniform numbers behind categorical samples, supplied from outside
//! instead of the device's generator.
//!
//! The parity tests (`tests/parity.rs`) feed octorm the draws the reference consumed, so that
//! both sides sample the same latents and actions and every later number can be compared. With
//! draws given on this thread, each categorical sample (latents: [`super::latent`]; imagined
//! actions: [`crate::agent::policy::PolicyKind::sample`]) takes the next block from the queue,
//! one uniform per categorical, and picks its class by inverse CDF: the number of classes whose
//! cumulative probability is below the uniform (the last class at most). Nothing changes while
//! no draws are given, which is always the case outside those tests.

use std::cell::RefCell;
use std::collections::VecDeque;

/// Named blocks of uniforms, in the order they are taken.
type Queue = VecDeque<(String, Vec<f32>)>;

thread_local! {
    static GIVEN: RefCell<Option<Queue>> = const { RefCell::new(None) };
}

/// Draws given to this thread until dropped (see the module doc).
#[must_use = "the draws are withdrawn when the guard is dropped"]
pub struct GivenDraws(());

/// Queues `draws` (a name for messages, one uniform per categorical) for this thread's
/// categorical samples, in the order they are taken.
pub fn give(draws: Vec<(String, Vec<f32>)>) -> GivenDraws {
    GIVEN.with(|g| *g.borrow_mut() = Some(draws.into()));
    GivenDraws(())
}

impl GivenDraws {
    /// Names of the blocks not taken yet.
    pub fn remaining(&self) -> Vec<String> {
        GIVEN.with(|g| {
            g.borrow()
                .as_ref()
                .map(|q| q.iter().map(|(n, _)| n.clone()).collect())
                .unwrap_or_default()
        })
    }
}

impl Drop for GivenDraws {
    fn drop(&mut self) {
        GIVEN.with(|g| *g.borrow_mut() = None);
    }
}

/// The next block of `n` given uniforms, if draws are given on this thread.
///
/// # Panics
/// If draws are given but the queue is empty or its next block has another length: the caller
/// samples in another order or shape than the draws were recorded in.
pub(crate) fn take(n: usize, what: &str) -> Option<Vec<f32>> {
    GIVEN.with(|g| {
        let mut g = g.borrow_mut();
        let queue = g.as_mut()?;
        let (name, block) = queue
            .pop_front()
            .unwrap_or_else(|| panic!("{what} needs {n} given draws, but none are left"));
        assert_eq!(
            block.len(),
            n,
            "{what} needs {n} draws, the next given block ({name}) has {}",
            block.len()
        );
        Some(block)
    })
}

/// Inverse-CDF classes of `rows` categoricals given as probabilities `[rows, classes]`
/// (normalised here), one uniform each.
pub(crate) fn inverse_cdf(probs: &[f32], classes: usize, uniforms: &[f32]) -> Vec<usize> {
    probs
        .chunks_exact(classes)
        .zip(uniforms)
        .map(|(p, &u)| {
            let total: f32 = p.iter().sum();
            let mut cumulative = 0f32;
            let mut below = 0;
            for &x in p {
                cumulative += x / total;
                below += usize::from(cumulative < u);
            }
            below.min(classes - 1)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_class_is_where_the_uniform_falls_in_the_cumulative_probabilities() {
        let p = [0.2, 0.5, 0.3, 1.0, 0.0, 0.0];
        assert_eq!(inverse_cdf(&p, 3, &[0.1, 0.9]), vec![0, 0]);
        assert_eq!(inverse_cdf(&p, 3, &[0.69, 0.0]), vec![1, 0]);
        assert_eq!(inverse_cdf(&p, 3, &[0.99999, 0.5]), vec![2, 0]);
    }

    #[test]
    fn given_blocks_are_taken_in_order_and_withdrawn_with_the_guard() {
        assert_eq!(take(1, "x"), None);
        let guard = give(vec![("a".into(), vec![0.5]), ("b".into(), vec![0.1, 0.2])]);
        assert_eq!(take(1, "x"), Some(vec![0.5]));
        assert_eq!(guard.remaining(), vec!["b".to_string()]);
        drop(guard);
        assert_eq!(take(2, "x"), None);
    }
}
