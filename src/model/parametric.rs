//! Built-in parametric implant models (to be written).
