//! The cmappo learner as a library: the training loop and learner core
//! ([`train`]), the gRPC service actors feed ([`service`]), checkpoints and
//! logs, evaluation of policies (the paper's Table I), episode rendering and
//! benchmarks. The `learner` binary is a thin command-line layer over it.

#![forbid(unsafe_code)]

pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod eval;
pub mod font;
pub mod plot;
pub mod policy;
pub mod render;
pub mod report;
pub mod runlog;
pub mod service;
pub mod tb;
pub mod train;
