//! (in progress: the suite's executor part)
