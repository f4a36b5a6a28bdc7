//! The validator's collector: each check adds `(key, problem)` where it fails, in the order
//! the checks run.

pub(super) struct Checker {
    pub(super) problems: Vec<(String, String)>,
}

impl Checker {
    pub(super) fn check(&mut self, ok: bool, key: &str, message: impl FnOnce() -> String) {
        if !ok {
            self.problems.push((key.to_string(), message()));
        }
    }

    pub(super) fn at_least<T: PartialOrd + std::fmt::Display + Copy>(
        &mut self,
        key: &str,
        v: T,
        min: T,
    ) {
        self.check(v >= min, key, || {
            format!("must be at least {min} (got {v})")
        });
    }

    /// `v <= max`: every size has a bound, so an absurd one is refused here instead of
    /// aborting an allocation after the warm-up.
    pub(super) fn at_most<T: PartialOrd + std::fmt::Display + Copy>(
        &mut self,
        key: &str,
        v: T,
        max: T,
    ) {
        self.check(v <= max, key, || format!("must be at most {max} (got {v})"));
    }

    /// `min <= v <= max`: [`at_least`](Self::at_least), then [`at_most`](Self::at_most).
    pub(super) fn within<T: PartialOrd + std::fmt::Display + Copy>(
        &mut self,
        key: &str,
        v: T,
        min: T,
        max: T,
    ) {
        self.at_least(key, v, min);
        self.at_most(key, v, max);
    }

    pub(super) fn positive(&mut self, key: &str, v: f64) {
        self.check(v.is_finite() && v > 0.0, key, || {
            format!("must be a positive number (got {v})")
        });
    }

    pub(super) fn non_negative(&mut self, key: &str, v: f64) {
        self.check(v.is_finite() && v >= 0.0, key, || {
            format!("must be zero or positive (got {v})")
        });
    }

    /// `lo <= v <= hi` (or `< hi` when `hi_open`).
    pub(super) fn in_range(&mut self, key: &str, v: f64, lo: f64, hi: f64, hi_open: bool) {
        let ok = v >= lo && if hi_open { v < hi } else { v <= hi };
        let close = if hi_open { ')' } else { ']' };
        self.check(ok, key, || {
            format!("must be in [{lo}, {hi}{close} (got {v})")
        });
    }
}
