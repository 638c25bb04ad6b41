//! The integration tests of volt-format, as one binary (so they link once).

mod hostile;
mod missing_code;
mod replay;
mod roundtrip;
mod seeds;
mod spec;
mod util;
mod versions;
mod writer;
