//! What stands between a model and the loop: the [`preflight`] every library passes in a
//! child process before it is mapped, the [`supervisor`] thread that ends a loop stuck in
//! a model's call, the [`crash`] memory that blames and quarantines the model a dead
//! daemon was running, and the model [`host`] that runs a model in a confined process of
//! its own (`[friction_model] isolation = "process"`).

pub mod crash;
pub mod host;
pub mod preflight;
pub mod supervisor;
