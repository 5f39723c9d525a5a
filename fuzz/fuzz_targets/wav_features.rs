//! The WAV decoder and the acoustic pipeline (resample, frames, VAD, summary).
#![no_main]
use libfuzzer_sys::fuzz_target;

#[path = "../common/wav.rs"]
mod wav;

fuzz_target!(|data: &[u8]| wav::run(data));
