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
