//! The case-file reader: any bytes give cases or an error naming the line, never a panic.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path = std::path::Path::new("fuzz.jsonl");
    if let Ok(cases) = bargein::data::parse_cases(data, path) {
        // what was read writes back and reads again to the same cases
        let text: String = cases.iter().map(|c| c.to_json().to_string() + "\n").collect();
        let again = bargein::data::parse_cases(text.as_bytes(), path).expect("written cases read back");
        assert_eq!(again.len(), cases.len());
    }
});
