//! Training: the learner core and its parts, and the in-process loop of
//! `learner train`.

pub mod adam;
pub mod gae;
pub mod learner;
pub mod losses;
mod phases;
pub mod run;
mod shaping;
pub mod teacher;
