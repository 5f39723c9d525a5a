//! The real-time session under random event streams: any order, times going back, NaN,
//! duplicated and missing events. It must refuse bad events without panicking, and keep going.
#![no_main]
use libfuzzer_sys::fuzz_target;

#[path = "../common/session_ops.rs"]
mod session_ops;

fuzz_target!(|data: &[u8]| session_ops::run(data));
