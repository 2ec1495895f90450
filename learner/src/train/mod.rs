//! The learner core and its parts: segments in, one CMAPPO update out. No
//! sockets and no threads of its own beyond the update's two phases; the
//! service and process wiring that feed it are in [`crate::run`].

pub mod adam;
pub mod gae;
mod goals;
pub mod learner;
pub mod losses;
mod phases;
mod shaping;
pub mod teacher;
