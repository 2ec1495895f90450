//! The cmappo learner as a library: evaluation of policies (the paper's
//! Table I), episode rendering and benchmarks. The `learner` binary is a thin
//! command-line layer over it; training and the gRPC service build on it.

pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod crc32c;
pub mod eval;
pub mod font;
pub mod plot;
pub mod policy;
pub mod render;
pub mod report;
pub mod runlog;
pub mod tb;
pub mod train;
