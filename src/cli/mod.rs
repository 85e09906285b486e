//! Subcommands of the `fluorotrack` binary that live outside `main.rs`.

pub mod acquisition;
pub mod calibrate;
pub mod console;
pub mod contours;
pub mod evaluate;
pub mod export;
pub mod recover;
pub mod register;
pub mod run;
pub mod soak;
pub mod synth;
pub mod track;
