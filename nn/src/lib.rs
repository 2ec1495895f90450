//! The cmappo tensor crate: custom CPU ops plugged into Candle's autograd
//! ([`ops`]) and the networks built on them ([`nets`]: policy, value and
//! the Intrinsic Curiosity Module of every [`cmappo_common::preset::ModelPreset`],
//! the learned `TeamPolicy`, safetensors helpers).
//!
//! The simulator and everything an environment needs live in
//! `cmappo-common`, which builds without Candle; this crate depends on it,
//! never the other way.

pub mod goalnet;
pub mod nets;
pub mod ops;
#[cfg(test)]
mod test_util;
