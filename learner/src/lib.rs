//! The cmappo learner as a library: the learner core ([`train`]: batch,
//! advantages, phases, losses, optimizer, teacher; no sockets), the gRPC
//! service actors feed ([`service`]), the process wiring of `learner train`
//! and `serve` that joins them ([`run`]), checkpoints and
//! logs, the ONNX export of a policy network ([`onnx`]), evaluation of
//! policies (the paper's Table I), episode rendering and benchmarks. The
//! `learner` binary is a thin command-line layer over it.

#![forbid(unsafe_code)]

pub mod agreement;
pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod eval;
pub mod font;
pub mod metrics;
pub mod onnx;
pub mod onnx_goals;
pub mod plot;
pub mod policy;
pub mod render;
pub mod report;
pub mod run;
pub mod runlog;
pub mod service;
pub mod tb;
pub mod train;
