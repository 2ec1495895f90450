//! The gRPC side of the learner: what handlers and the training thread
//! share ([`hub`]) and the server itself ([`server`]).

pub mod hub;
pub mod server;
