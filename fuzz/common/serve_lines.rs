//! The `serve` line parser: every line, however broken, gets exactly one JSON reply line with
//! the protocol version, and the connection goes on.
//! (shared by the fuzz target and tests/fuzz_regressions.rs)

use bargein::classify::RulesClassifier;
use bargein::serve::{Connection, SharedClassifier};
use std::sync::Arc;

pub fn run(data: &[u8]) {
    let mut c = Connection::new(SharedClassifier(Arc::new(RulesClassifier)), Default::default());
    let text = String::from_utf8_lossy(data);
    for (i, line) in text.split('\n').enumerate() {
        let reply = c.handle_line(line);
        assert!(!reply.contains('\n'), "one reply line");
        let v: serde_json::Value = serde_json::from_str(&reply).expect("replies are JSON");
        assert_eq!(v["v"], 1);
        assert_eq!(v["line"].as_u64(), Some(i as u64 + 1));
    }
}
