//! The binary tile-frame decoder on arbitrary bytes: a frame or an error, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = kiln::server::frame::decode(data);
});
