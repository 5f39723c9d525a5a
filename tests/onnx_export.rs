//! `bargein export`: the ONNX graph gives the Rust student's calibrated probabilities
//! (checked in onnxruntime by tests/onnx/parity.py on cases of data/test.jsonl, half of them
//! with acoustic tokens from the fixture WAVs), and the safetensors copy reloads identically.

use bargein::classify::{Classifier, StudentClassifier};
use bargein::data::read_cases;
use bargein::features::summary::AcousticSummary;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("bargein-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn export(format: &str, out: &Path) {
    let o = Command::new(env!("CARGO_BIN_EXE_bargein"))
        .args(["export", "--model", "models/default", "--format", format, "--out"])
        .arg(out)
        .current_dir(root())
        .output()
        .expect("binary runs");
    assert!(o.status.success(), "export failed: {}", String::from_utf8_lossy(&o.stderr));
}

fn fixture_summaries() -> Vec<AcousticSummary> {
    let dir = root().join("tests/fixtures/audio");
    let mut wavs: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "wav"))
        .collect();
    wavs.sort();
    wavs.iter()
        .filter_map(|p| {
            let a = bargein::features::audio::read_wav(p).unwrap();
            let x = bargein::features::audio::resample_to_16k(&a.samples, a.rate).unwrap();
            bargein::pipeline::audio_input(&x, &Default::default(), None).map(|i| i.summary)
        })
        .collect()
}

/// python3 with numpy and onnxruntime, or a failure that says what to install.
fn python_with_onnxruntime() -> &'static str {
    let ok = Command::new("python3")
        .args(["-c", "import numpy, onnxruntime"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    assert!(
        ok,
        "the ONNX parity test needs python3 with numpy and onnxruntime: \
         `python3 -m pip install numpy onnxruntime==1.32.0` (.ci/run installs them)"
    );
    "python3"
}

#[test]
fn onnx_probabilities_match_the_rust_student() {
    let python = python_with_onnxruntime();
    let dir = temp_dir("onnx");
    let out = dir.join("export");
    export("onnx", &out);
    for f in ["model.onnx", "config.json", "tokenizer.json"] {
        assert!(out.join(f).is_file(), "{f} written");
    }
    let student = StudentClassifier::load(root().join("models/default")).unwrap();
    // the exported config carries the model config and the feature recipe
    let config: Value = serde_json::from_slice(&std::fs::read(out.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["temperature"], json!(student.config.temperature));
    assert_eq!(config["lexical"]["max_len"], json!(student.config.lexical.max_len));
    assert_eq!(config["features"]["n_mels"], json!(80));
    assert_eq!(config["onnx"]["opset"], json!(17));
    assert_eq!(config["labels"][3], "disruptive");

    let summaries = fixture_summaries();
    assert!(summaries.len() >= 10, "acoustic summaries from the fixture WAVs");
    let test_cases = read_cases(root().join("data/test.jsonl")).unwrap();
    let mut cases = Vec::new();
    let mut rust_probs = Vec::new();
    for (i, c) in test_cases.iter().step_by(12).take(150).enumerate() {
        let acoustic = (i % 2 == 1).then(|| &summaries[(i / 2) % summaries.len()]);
        let mi = bargein::train::student_case_input(&student, c, acoustic).unwrap();
        // what StudentClassifier::classify returns
        let p = student.probs(&mi);
        rust_probs.push(p);
        cases.push(json!({
            "id": c.id,
            "input_ids": mi.ids,
            "type_ids": mi.type_ids,
            "timing": mi.timing,
            "acoustic": mi.acoustic.map(|a| a.iter().map(|t| t.to_vec()).collect::<Vec<_>>()),
            "wide_rows": mi.wide,
            "probs": p,
        }));
    }
    // the classify path gives the same numbers as written (through the pipeline's input)
    let q = bargein::pipeline::Query::from_case(&test_cases[0]);
    let d = bargein::pipeline::Decider::new(Box::new(StudentClassifier::load(root().join("models/default")).unwrap()));
    let probs = d.decide_with_intent(&q).unwrap().probs.unwrap();
    for (a, b) in probs.0.iter().zip(&rust_probs[0]) {
        assert!((a - b).abs() < 1e-6, "pipeline probs {:?} vs {:?}", probs.0, rust_probs[0]);
    }
    assert_eq!(student.name(), "student");
    let n = cases.len();
    assert!(n >= 100, "{n} cases");
    let payload = json!({
        "pad_id": student.encoder.pad,
        "acoustic_tokens": student.config.model.acoustic_tokens,
        "acoustic_dim": student.config.model.acoustic_dim,
        // the padding row of the linear companion's table (null: the model has none)
        "wide_pad": student.config.wide.as_ref().map(|w| w.features),
        "cases": cases,
    });
    let cases_path = dir.join("cases.json");
    std::fs::write(&cases_path, serde_json::to_vec(&payload).unwrap()).unwrap();
    let report_path = dir.join("report.json");
    let o = Command::new(python)
        .arg(root().join("tests/onnx/parity.py"))
        .arg(out.join("model.onnx"))
        .arg(&cases_path)
        .arg(&report_path)
        .output()
        .unwrap();
    assert!(o.status.success(), "parity.py failed: {}", String::from_utf8_lossy(&o.stderr));
    let report: Value = serde_json::from_slice(&std::fs::read(&report_path).unwrap()).unwrap();
    eprintln!("onnx parity: {report}");
    assert_eq!(report["n"], json!(n));
    assert_eq!(report["n_audio"], json!(n / 2));
    let diff = report["max_abs_diff"].as_f64().unwrap();
    let batched = report["batched_max_abs_diff"].as_f64().unwrap();
    assert!(diff <= 1e-4, "ONNX (batch 1) differs from Rust by {diff}");
    assert!(batched <= 1e-4, "ONNX (padded batch) differs from Rust by {batched}");
    let checker = report["onnx_checker"].as_str().unwrap();
    assert!(!checker.starts_with("failed"), "onnx.checker: {checker}");
    assert_eq!(report["argmax_agree"], json!(n), "{report}");
    assert_eq!(report["batched_argmax_agree"], json!(n), "{report}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn safetensors_export_reloads_to_the_same_probabilities() {
    let dir = temp_dir("st-export");
    let out = dir.join("copy");
    export("safetensors", &out);
    let a = StudentClassifier::load(root().join("models/default")).unwrap();
    let b = StudentClassifier::load(&out).unwrap();
    assert_eq!(a.config, b.config);
    for c in read_cases(root().join("data/test.jsonl")).unwrap().iter().take(20) {
        let mi = bargein::train::student_case_input(&a, c, None).unwrap();
        assert_eq!(a.probs(&mi), b.probs(&mi));
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn export_errors_name_the_input() {
    let dir = temp_dir("export-bad");
    let o = Command::new(env!("CARGO_BIN_EXE_bargein"))
        .args(["export", "--model", "/no/such/model", "--format", "onnx", "--out"])
        .arg(dir.join("x"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("/no/such/model"), "{err}");
    let o = Command::new(env!("CARGO_BIN_EXE_bargein"))
        .args(["export", "--model", "models/default", "--format", "tflite", "--out"])
        .arg(dir.join("x"))
        .current_dir(root())
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("tflite"));
    std::fs::remove_dir_all(&dir).unwrap();
}
