//! Byte-level emulators of the rig's devices.

pub mod d4100;
pub mod pulser;
pub mod tbd;
