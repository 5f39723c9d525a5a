//! The `serve` line parser: every line, however broken, gets exactly one JSON reply line with
//! the protocol version, and the connection goes on.
#![no_main]
use libfuzzer_sys::fuzz_target;

#[path = "../common/serve_lines.rs"]
mod serve_lines;

fuzz_target!(|data: &[u8]| serve_lines::run(data));
