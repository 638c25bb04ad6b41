//! `volt-render`: scenes, camera paths, the split-and-collapse working set and the ray casters.

pub mod accuracy;
pub mod backend;
pub mod camera;
pub mod cut;
pub mod frames;
pub mod image;
pub mod pagetable;
pub mod scene;
pub mod session;
pub mod store;
pub mod transfer;
pub mod view;
