//! `volt-render`: scenes, camera paths, the split-and-collapse working set and the ray casters.

pub mod camera;
pub mod scene;
pub mod transfer;
