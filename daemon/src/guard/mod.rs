//! What stands between a model and the loop: the [`preflight`] every library passes in a
//! child process before it is mapped, the [`supervisor`] thread that ends a loop stuck in
//! a model's call, and the [`crash`] memory that blames and quarantines the model a dead
//! daemon was running.

pub mod crash;
pub mod preflight;
pub mod supervisor;
