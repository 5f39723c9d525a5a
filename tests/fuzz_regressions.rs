//! Inputs the fuzzers flagged, replayed through the same code as the fuzz targets.

#[path = "../fuzz/common/session_ops.rs"]
mod session_ops;

use std::time::{Duration, Instant};

/// libFuzzer reported a timeout (> 1 s) on this 854-byte event stream during the long run, with
/// the machine's two cores shared by two training runs. Replayed alone it takes 2-7 ms; it stays
/// here to catch a real hang: it must finish, without a panic, well inside libFuzzer's 1 s.
#[test]
fn session_events_timeout_under_load() {
    let data = std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/fuzz/session_events-timeout-under-load.bin"
    ))
    .unwrap();
    assert_eq!(data.len(), 854);
    let started = Instant::now();
    session_ops::run(&data);
    assert!(started.elapsed() < Duration::from_secs(1), "{:?}", started.elapsed());
}

#[path = "../fuzz/common/serve_lines.rs"]
mod serve_lines;
#[path = "../fuzz/common/wav.rs"]
mod wav;

fn replay(name: &str, run: fn(&[u8])) {
    let data = std::fs::read(format!("{}/tests/fixtures/fuzz/{name}", env!("CARGO_MANIFEST_DIR"))).unwrap();
    let started = Instant::now();
    run(&data);
    assert!(started.elapsed() < Duration::from_secs(1), "{name}: {:?}", started.elapsed());
}

/// Flagged as a timeout in the same loaded long run; alone it takes under 1 ms.
#[test]
fn serve_line_timeout_under_load() {
    replay("serve_line-timeout-under-load.bin", serve_lines::run);
}

/// Flagged as a timeout in the same loaded long run (a 3.6 kB WAV); alone it takes about 1 ms.
#[test]
fn wav_features_timeout_under_load() {
    replay("wav_features-timeout-under-load.bin", wav::run);
}
