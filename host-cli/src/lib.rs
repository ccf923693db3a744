//! The limbrig host library: what the `limbrig` CLI does, as functions other programs can call.
//!
//! Modules arrive with their issues: the geometry benchmark (issue 2), the session store and
//! capture client (issue 6) with `inspect` to show and export a stored session, the template arm
//! (issue 8), `register` (issue 14) and `pipeline`, the whole job from
//! a session to the rigged model and its report (issue 17). This library never depends on the daemon
//! or the simulated ring; only the `limbrig` binary does, for `limbrig demo` and `limbrig sim`.

pub mod bench;
pub mod calibrate;
pub mod capture;
pub mod inspect;
pub mod landmarks;
pub mod pipeline;
pub mod register;
pub mod ring_calibration;
pub mod session;
pub mod template_cli;

/// Pictures of scans (its own crate, `limbrig-preview`), re-exported for the CLI's callers.
pub use limbrig_preview as preview;

/// The template arm (its own crate, `limbrig-template`), re-exported for the CLI's callers.
pub use limbrig_template as template;
