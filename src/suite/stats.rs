//! (in progress: the suite's report part)
