//! Fuzzes the D4100 USB protocol layer: setup-packet parsing, the emulator-side request
//! decoder, every reply decoder, the Intel HEX firmware reader and the row-engine model, all of
//! which take bytes from the USB bus or from a user's file.
#![no_main]

use libfuzzer_sys::fuzz_target;

// The body is shared with the crate's unit tests so that it is compiled and run by
// `cargo test` too; see the file for the input format.
include!("../../firmware-protocols/src/d4100/fuzz_body.rs");

fuzz_target!(|data: &[u8]| {
    fuzz_d4100(data);
});
