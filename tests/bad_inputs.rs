//! The bad-input catalogue: one table of hostile and broken inputs across the command line, the
//! library and `serve`. For each: the exact exit code (or error), an error that names the input,
//! and no output written half-way.

mod common;

use bargein::classify::RulesClassifier;
use bargein::serve::{Connection, SharedClassifier};
use bargein::session::{Event, Session, SessionConfig, SessionError};
use common::fake_llm::{refused_url, FakeLlm, Reply};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

struct Dir(PathBuf);

impl Dir {
    fn new() -> Dir {
        let d = std::env::temp_dir().join(format!("bargein-bad-inputs-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        Dir(d)
    }
    fn file(&self, name: &str, bytes: impl AsRef<[u8]>) -> String {
        let p = self.0.join(name);
        std::fs::write(&p, bytes).unwrap();
        p.to_string_lossy().into_owned()
    }
    fn path(&self, name: &str) -> String {
        self.0.join(name).to_string_lossy().into_owned()
    }
}

impl Drop for Dir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A WAV header and `n` zero samples, with any header values.
fn wav(rate: u32, bits: u16, format: u16, channels: u16, n: usize) -> Vec<u8> {
    let data = vec![0u8; n * (bits as usize / 8).max(1) * channels as usize];
    let mut v = b"RIFF".to_vec();
    v.extend((36 + data.len() as u32).to_le_bytes());
    v.extend(b"WAVEfmt ");
    v.extend(16u32.to_le_bytes());
    v.extend(format.to_le_bytes());
    v.extend(channels.to_le_bytes());
    v.extend(rate.to_le_bytes());
    v.extend(rate.wrapping_mul(bits as u32 / 8 * channels as u32).to_le_bytes());
    v.extend((bits / 8 * channels).to_le_bytes());
    v.extend(bits.to_le_bytes());
    v.extend(b"data");
    v.extend((data.len() as u32).to_le_bytes());
    v.extend(data);
    v
}

struct CliCase {
    name: &'static str,
    args: Vec<String>,
    env: Vec<(&'static str, String)>,
    code: i32,
    /// The error must contain this (the input's name: a path, a flag, a field).
    names: String,
    /// This path must not exist afterwards (nothing written half-way).
    no_output: Option<String>,
}

fn case(name: &'static str, args: &[&str], code: i32, names: &str) -> CliCase {
    CliCase {
        name,
        args: args.iter().map(|s| s.to_string()).collect(),
        env: vec![],
        code,
        names: names.to_string(),
        no_output: None,
    }
}

fn classify_with(extra: &[&str]) -> Vec<String> {
    let mut v: Vec<String> = ["classify", "--robot-text", "We need the parachute. It gives shade and it is a signal."]
        .iter()
        .map(|s| s.to_string())
        .collect();
    v.extend(extra.iter().map(|s| s.to_string()));
    v
}

fn cases_file(d: &Dir, name: &str, lines: &[&str]) -> String {
    d.file(name, lines.join("\n") + "\n")
}

const GOOD: &str = r#"{"id": "a", "robot_text": "We need the parachute. It gives shade.", "elapsed_s": 2.0, "user_text": "what?", "label": "cooperative-clarification"}"#;

#[test]
fn the_bad_input_catalogue() {
    let d = Dir::new();
    let mut table: Vec<CliCase> = Vec::new();

    // ---- case files (eval) ----
    let f = cases_file(&d, "malformed.jsonl", &[GOOD, "{\"id\": \"b\", \"robot_text\": "]);
    table.push(case("malformed JSON line", &["eval", "--data", &f], 2, &format!("{f}:2")));
    let f = d.file("truncated.jsonl", format!("{GOOD}\n{}", &GOOD[..60]));
    table.push(case("truncated last line", &["eval", "--data", &f], 2, &format!("{f}:2")));
    let f = cases_file(&d, "type.jsonl", &[&GOOD.replace("2.0", "\"two\"")]);
    table.push(case("wrong type", &["eval", "--data", &f], 2, "elapsed_s"));
    let f =
        cases_file(&d, "missing.jsonl", &[r#"{"id": "a", "elapsed_s": 1, "user_text": "x", "label": "disruptive"}"#]);
    table.push(case("missing required field", &["eval", "--data", &f], 2, "robot_text"));
    let f = cases_file(&d, "neg.jsonl", &[&GOOD.replace("2.0", "-3")]);
    table.push(case("negative time", &["eval", "--data", &f], 2, "elapsed_s"));
    let f = cases_file(&d, "inf.jsonl", &[&GOOD.replace("2.0", "1e999")]);
    table.push(case("infinite time", &["eval", "--data", &f], 2, &format!("{f}:1")));
    let f = cases_file(&d, "nan.jsonl", &[&GOOD.replace("2.0", "NaN")]);
    table.push(case("NaN time", &["eval", "--data", &f], 2, &format!("{f}:1")));
    let f = cases_file(&d, "label.jsonl", &[&GOOD.replace("cooperative-clarification", "neutral")]);
    table.push(case("unknown label", &["eval", "--data", &f], 2, "label"));
    let f = d.file("latin1.jsonl", [GOOD.as_bytes(), b"\n{\"id\": \"caf\xe9\"}\n"].concat());
    table.push(case("non-UTF-8 text", &["eval", "--data", &f], 2, "UTF-8"));
    let f = cases_file(&d, "dup.jsonl", &[GOOD, GOOD]);
    table.push(case("duplicate id", &["eval", "--data", &f], 2, "\"a\""));
    let f = d.path("absent.jsonl");
    table.push(case("missing case file", &["eval", "--data", &f], 2, &f));

    // ---- classify arguments ----
    table.push(case(
        "NaN elapsed",
        &classify_with(&["--elapsed", "NaN", "--user-text", "x"]).iter().map(String::as_str).collect::<Vec<_>>(),
        2,
        "--elapsed",
    ));
    table.push(case(
        "negative elapsed",
        &classify_with(&["--elapsed=-1", "--user-text", "x"]).iter().map(String::as_str).collect::<Vec<_>>(),
        2,
        "--elapsed",
    ));
    table.push(case(
        "said words past the end",
        &classify_with(&["--elapsed", "1", "--user-text", "x", "--said-words", "500"])
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
        2,
        "--said-words",
    ));

    // ---- audio ----
    let audio_case = |name: &'static str, file: &str, names: &str| {
        let args = classify_with(&["--elapsed", "2", "--user-text", "what", "--audio", file]);
        case(name, &args.iter().map(String::as_str).collect::<Vec<_>>(), 2, names)
    };
    let f = d.file("empty.wav", b"");
    table.push(audio_case("0-length audio", &f, &f));
    let f = d.file("rate1.wav", wav(1, 16, 1, 1, 100));
    table.push(audio_case("absurd sample rate (1 Hz)", &f, "sample rate 1 Hz"));
    let f = d.file("rate4g.wav", wav(4_000_000_000, 16, 1, 1, 100));
    table.push(audio_case("absurd sample rate (4 GHz)", &f, &f));
    let f = d.file("alaw.wav", wav(16000, 8, 6, 1, 1600));
    table.push(audio_case("unsupported sample format (A-law)", &f, &f));
    let f = d.file("bits12.wav", wav(16000, 12, 1, 1, 1600));
    table.push(audio_case("wrong sample size (12 bits in 1 byte)", &f, &f));
    let f = d.file("text.wav", b"this is not audio\n");
    table.push(audio_case("not a WAV at all", &f, &f));
    let f = d.file("long.wav", wav(1000, 16, 1, 1, 1000 * 16 * 60));
    table.push(audio_case("16 minutes of audio", &f, "longer than the 900 s"));
    let f = d.path("nowhere.wav");
    table.push(audio_case("missing audio file", &f, &f));

    // ---- models ----
    let model_case = |name: &'static str, dir: &str, names: &str| {
        let mut args = classify_with(&["--elapsed", "2", "--user-text", "what", "--model", dir]);
        args.insert(1, "--classifier=student".into());
        case(name, &args.iter().map(String::as_str).collect::<Vec<_>>(), 2, names)
    };
    table.push(model_case("model directory missing", &d.path("no-model"), "no-model"));
    let m = d.path("no-weights");
    std::fs::create_dir_all(&m).unwrap();
    for f in ["config.json", "tokenizer.json"] {
        std::fs::copy(Path::new(ROOT).join("models/default").join(f), Path::new(&m).join(f)).unwrap();
    }
    table.push(model_case("model without its weights", &m, "model.safetensors"));
    let m = d.path("corrupt");
    std::fs::create_dir_all(&m).unwrap();
    for f in ["config.json", "tokenizer.json"] {
        std::fs::copy(Path::new(ROOT).join("models/default").join(f), Path::new(&m).join(f)).unwrap();
    }
    let weights = std::fs::read(Path::new(ROOT).join("models/default/model.safetensors")).unwrap();
    std::fs::write(Path::new(&m).join("model.safetensors"), &weights[..weights.len() / 3]).unwrap();
    table.push(model_case("corrupt model weights", &m, "model.safetensors"));
    let out = d.path("export-out");
    let mut c = case(
        "export of a missing model",
        &["export", "--model", &d.path("no-model"), "--format", "onnx", "--out", &out],
        2,
        "no-model",
    );
    c.no_output = Some(out);
    table.push(c);

    // ---- configuration and scripts ----
    let f = d.file("bad.toml", "epochs = \"many\"\n[[[");
    table.push(case("training config not TOML", &["train", "--config", &f, "--out", &d.path("m")], 2, &f));
    let f = d.file("script.json", "{\"turns\": [{\"robot\": 5}]}");
    table.push(case("script with a wrong type", &["simulate", &f], 2, &f));

    // ---- the LLM ----
    let input = cases_file(&d, "to-label.jsonl", &[GOOD]);
    let out = d.path("labelled.jsonl");
    let mut c = case(
        "label with an unreachable LLM",
        &["label", "--data", &input, "--out", &out, "--deadline-ms", "2000"],
        1,
        "not labelled",
    );
    c.env = vec![("BARGEIN_LLM_URL", refused_url()), ("BARGEIN_LLM_MODEL", "m".into())];
    c.no_output = Some(out.clone());
    table.push(c);
    let server = FakeLlm::start(|_, _| Reply::raw(500, "{\"error\": \"down\"}"));
    let out2 = d.path("labelled-2.jsonl");
    let mut c =
        case("label with a failing LLM (HTTP 500)", &["label", "--data", &input, "--out", &out2], 1, "not labelled");
    c.env = vec![("BARGEIN_LLM_URL", server.url()), ("BARGEIN_LLM_MODEL", "m".into())];
    c.no_output = Some(out2);
    table.push(c);
    let mut c = case("LLM URL that is not http(s)", &["label", "--data", &input, "--out", &out], 2, "BARGEIN_LLM_URL");
    c.env = vec![("BARGEIN_LLM_URL", "file:///etc/passwd".into()), ("BARGEIN_LLM_MODEL", "m".into())];
    table.push(c);

    let mut failures = Vec::new();
    for c in &table {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_bargein"));
        cmd.args(&c.args).current_dir(ROOT).env_remove("BARGEIN_LLM_URL").env_remove("OPENAI_API_KEY");
        for (k, v) in &c.env {
            cmd.env(k, v);
        }
        let o = cmd.output().unwrap();
        let stderr = String::from_utf8_lossy(&o.stderr);
        if o.status.code() != Some(c.code) {
            failures.push(format!("{}: exit {:?}, want {}: {stderr}", c.name, o.status.code(), c.code));
        } else if !stderr.contains(&c.names) {
            failures.push(format!("{}: error does not name {:?}: {stderr}", c.name, c.names));
        } else if stderr.contains("panicked") {
            failures.push(format!("{}: panicked: {stderr}", c.name));
        }
        if let Some(p) = &c.no_output {
            if Path::new(p).exists() {
                failures.push(format!("{}: {p} was written", c.name));
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));

    // ---- 1 MB transcript: decided, not refused ----
    let huge = "word ".repeat(200_000);
    let line = GOOD.replace("\"what?\"", &format!("\"{huge}\""));
    let f = cases_file(&d, "huge.jsonl", &[&line]);
    let o = Command::new(env!("CARGO_BIN_EXE_bargein"))
        .args(["eval", "--data", &f, "--json"])
        .current_dir(ROOT)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["n"], 1);

    // ---- library: the session refuses bad events and stays as it was ----
    let mut s = Session::new(SessionConfig::default(), Box::new(RulesClassifier));
    let text = "We need the parachute. It gives shade and it is a signal.";
    s.handle(Event::RobotTurnStarted { t: 1.0, text: text.into(), word_times: None, end_s: None }).unwrap();
    type Check = fn(&SessionError) -> bool;
    let lib: Vec<(&str, Event, Check)> = vec![
        ("time going back", Event::Tick { t: 0.5 }, |e| matches!(e, SessionError::TimeWentBack { .. })),
        ("NaN time", Event::UserSpeechStarted { t: f64::NAN }, |e| matches!(e, SessionError::BadTime { .. })),
        ("infinite time", Event::Tick { t: f64::INFINITY }, |e| matches!(e, SessionError::BadTime { .. })),
        (
            "word times for another text",
            Event::RobotTurnStarted { t: 2.0, text: text.into(), word_times: Some(vec![0.0, 0.2]), end_s: None },
            |e| matches!(e, SessionError::BadTurn(_)),
        ),
        (
            "word times going back",
            Event::RobotTurnStarted {
                t: 2.0,
                text: "a b c".into(),
                word_times: Some(vec![0.0, 0.5, 0.2]),
                end_s: None,
            },
            |e| matches!(e, SessionError::BadTurn(_)),
        ),
        ("progress past the end", Event::TtsProgress { t: 2.0, word: 99 }, |e| {
            matches!(e, SessionError::BadProgress { .. })
        }),
    ];
    for (name, ev, want) in &lib {
        let err = s.handle(ev.clone()).expect_err(name);
        assert!(want(&err), "{name}: {err}");
        assert!(!err.to_string().is_empty());
        assert!(s.robot_speaking(), "{name}: the turn goes on");
    }
    // after all that, the session still works
    assert_eq!(s.handle(Event::UserSpeechStarted { t: 3.0 }).unwrap().len(), 1);

    // ---- serve: every bad line gets an error line naming what was wrong, the stream goes on ----
    let mut c = Connection::new(SharedClassifier(Arc::new(RulesClassifier)), SessionConfig::default());
    let serve: Vec<(&str, String, &str, &str)> = vec![
        ("not JSON", "{oops".into(), "bad_json", "not JSON"),
        ("not an object", "[1, 2]".into(), "not_an_object", "object"),
        ("unknown event", r#"{"event": "dance", "t": 1}"#.into(), "unknown_event", "dance"),
        ("missing field", r#"{"event": "asr_final", "t": 1}"#.into(), "bad_event", "text"),
        ("wrong type", r#"{"event": "tick", "t": "soon"}"#.into(), "bad_event", "invalid type"),
        ("wrong version", r#"{"v": 7, "event": "tick", "t": 1}"#.into(), "bad_version", "`v`"),
        ("unknown op", r#"{"op": "explode"}"#.into(), "unknown_op", "explode"),
        ("bad config", r#"{"op": "configure", "config": {"hold_s": "x"}}"#.into(), "bad_config", "config"),
        ("time going back", r#"{"event": "tick", "t": -5}"#.into(), "session", "before"),
    ];
    c.handle_line(r#"{"event": "tick", "t": 1}"#);
    for (i, (name, line, code, names)) in serve.iter().enumerate() {
        let v: serde_json::Value = serde_json::from_str(&c.handle_line(line)).unwrap();
        assert_eq!(v["type"], "error", "{name}");
        assert_eq!(v["code"], *code, "{name}: {v}");
        assert_eq!(v["line"].as_u64(), Some(i as u64 + 2), "{name}");
        assert!(v["message"].as_str().unwrap().contains(names), "{name}: {v}");
    }
    let ok: serde_json::Value = serde_json::from_str(&c.handle_line(r#"{"event": "tick", "t": 2}"#)).unwrap();
    assert_eq!(ok["type"], "steps");

    let total = table.len() + 1 + lib.len() + serve.len();
    assert!(total >= 25, "{total} entries");
    println!(
        "bad-input catalogue: {total} entries ({} CLI, 1 huge transcript, {} library, {} serve)",
        table.len(),
        lib.len(),
        serve.len()
    );
}
