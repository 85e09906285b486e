//! The streaming tracker (issue 5): the stages that take frames from a capture adapter through
//! distortion correction, contour detection, registration and depth refinement to the
//! recorder. This module holds what the stages share; [`capture`] is where frames enter.

pub mod capture;
