//! The streaming tracker: stages connected by messages, as threads or as processes.
//!
//! ```text
//! capture → correction → contours → registration (femoral) → depth (femoral) ─┐
//!                           ↑    └→ registration (tibial)  → depth (tibial)  ─┤→ recorder
//!                           └──────── refined poses (warm start) ←────────────┘
//! ```
//!
//! Each stage's logic is a plain type in [`stages`] that takes a message and returns the
//! next; [`transport`] moves the messages (iceoryx2 shared memory between processes,
//! crossbeam channels between threads), [`services`] sets every queue, and [`supervisor`]
//! starts, watches and restarts the stage processes.

pub mod capture;
pub mod messages;
pub mod runner;
pub mod services;
pub mod session;
pub mod soak;
pub mod stages;
pub mod supervisor;
pub mod transport;
