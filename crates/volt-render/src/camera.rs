//! camera (being written).
