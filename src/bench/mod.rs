//! The benchmarks behind `octorm bench`, apart from the code they time: the world model's two
//! hot paths (a gradient step and imagination, the paper's runtime table) and a whole train step
//! per part (world-model update, imagination, actor-critic update, the acting policy). The
//! ONNX extractors' timing lives with them in `objects`; `benches/` holds the cargo benches.

pub mod train_step;
pub mod world_model;
