//! End-to-end tests: the real `volt-brick` and `volt-render` binaries on real and synthetic
//! volumes, in temporary directories. One test binary, so that it links once.

mod accuracy;
mod brick;
mod netcdf;
mod quantize;
mod render;
mod util;
