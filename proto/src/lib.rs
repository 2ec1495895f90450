//! The cmappo.v1 gRPC contract (`cmappo/v1/cmappo.proto`), generated at build
//! time with protox (no system protoc), and the one place where wire types
//! become domain types: every conversion from the wire validates. Also the
//! ONNX model messages ([`onnx`]) of the policy export.

#![forbid(unsafe_code)]

pub mod convert;

pub use prost;
pub use tonic;

/// The generated messages, client and server.
#[allow(
    missing_debug_implementations,
    unused_qualifications,
    clippy::all,
    clippy::unwrap_used
)]
pub mod pb {
    tonic::include_proto!("cmappo.v1");
}

/// The ONNX model messages (`onnx/onnx.proto`: the subset of the official
/// schema, same names and field numbers, that a policy export writes), for
/// `learner export --onnx`.
#[allow(
    missing_debug_implementations,
    unused_qualifications,
    clippy::all,
    clippy::unwrap_used
)]
pub mod onnx {
    include!(concat!(env!("OUT_DIR"), "/onnx.rs"));
}

pub use convert::{
    Joining, MAX_ACTOR_ENVS, WireError, check_actor_id, config_hash, join_from_wire, pack_cells,
    policy_update, rollout_from_join, rollout_to_join, segment_from_wire, segment_to_wire,
    unpack_cells, verify_policy_update,
};

/// The service name, as the health service reports it.
pub const SERVICE_NAME: &str = "cmappo.v1.Learner";

/// Largest weight update (a policy's safetensors bytes) either side sends or
/// accepts. The paper network on 84x84 inputs is about 0.6 MB.
pub const MAX_POLICY_BYTES: usize = 64 << 20;

/// Default limit of one trajectory chunk at the learner. A 64x64 segment of
/// the longest allowed length (1024 steps) packed is about 1 MiB of cells
/// plus 10 agents' logits.
pub const DEFAULT_MAX_CHUNK_BYTES: usize = 4 << 20;
