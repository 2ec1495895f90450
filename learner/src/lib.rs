//! The cmappo learner as a library: evaluation of policies (the paper's
//! Table I), episode rendering and benchmarks. The `learner` binary is a thin
//! command-line layer over it; training and the gRPC service build on it.

pub mod bench;
pub mod eval;
pub mod font;
pub mod render;
pub mod report;
