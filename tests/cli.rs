//! Runs the real binary: classify, eval, simulate, and bad input with exit code 2.

use serde_json::Value;
use std::io::Write;
use std::path::PathBuf;
use std::process::{Command, Output};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_bargein"))
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn run(args: &[&str]) -> Output {
    bin().args(args).current_dir(root()).output().expect("binary runs")
}

fn stdout_json(out: &Output) -> Value {
    assert!(out.status.success(), "failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("one JSON object")
}

fn temp_file(name: &str, bytes: &[u8]) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("bargein-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join(name);
    std::fs::File::create(&p).unwrap().write_all(bytes).unwrap();
    p
}

const ROBOT: &str = "Great! The flashlight is now on our list. Next, I suggest the parachute. It can be used as a shelter and for signaling.";

#[test]
fn classify_json_has_the_contract_keys() {
    let out = run(&[
        "classify",
        "--classifier",
        "rules",
        "--robot-text",
        ROBOT,
        "--elapsed",
        "3.3",
        "--user-text",
        "okay",
        "--json",
    ]);
    let v = stdout_json(&out);
    assert_eq!(v["intent"], "cooperative-agreement");
    assert_eq!(v["strategy"], "continue");
    assert_eq!(v["decided_by"], "rules");
    let probs = v["probs"].as_object().unwrap();
    assert_eq!(probs.len(), 4);
    let sum: f64 = probs.values().map(|p| p.as_f64().unwrap()).sum();
    assert!((sum - 1.0).abs() < 1e-4, "{sum}");
    let conf = v["confidence"].as_f64().unwrap();
    assert!((conf - probs["cooperative-agreement"].as_f64().unwrap()).abs() < 1e-4);
    assert_eq!(v["said_words"], 10);
}

#[test]
fn classify_rules_and_overrides() {
    let wake = stdout_json(&run(&[
        "classify",
        "--robot-text",
        ROBOT,
        "--elapsed",
        "3.3",
        "--user-text",
        "Luna, stop!",
        "--json",
    ]));
    assert_eq!((wake["strategy"].as_str(), wake["decided_by"].as_str()), (Some("yield-immediately"), Some("rule")));
    let name = stdout_json(&run(&[
        "classify",
        "--robot-text",
        ROBOT,
        "--elapsed",
        "3.3",
        "--user-text",
        "pepper wait",
        "--robot-name",
        "Pepper",
        "--json",
    ]));
    assert_eq!(name["decided_by"], "rule");
    let late = stdout_json(&run(&[
        "classify",
        "--robot-text",
        ROBOT,
        "--elapsed",
        "3.3",
        "--remaining",
        "1.99",
        "--user-text",
        "what about water",
        "--json",
    ]));
    assert_eq!(late["strategy"], "finish-up");
    let early = stdout_json(&run(&[
        "classify",
        "--robot-text",
        ROBOT,
        "--elapsed",
        "0.5",
        "--user-text",
        "what about water",
        "--json",
    ]));
    assert_eq!(early["strategy"], "ignore");
    let wrap = stdout_json(&run(&[
        "classify",
        "--robot-text",
        ROBOT,
        "--elapsed",
        "2.0",
        "--user-text",
        "no we need water first",
        "--json",
    ]));
    assert_eq!(wrap["strategy"], "ack-and-wrap-up");
    let longer = stdout_json(&run(&[
        "classify",
        "--robot-text",
        ROBOT,
        "--elapsed",
        "3.3",
        "--user-text",
        "yeah okay sure",
        "--json",
    ]));
    assert_eq!(longer["strategy"], "ack-and-continue");
    let three = stdout_json(&run(&[
        "classify",
        "--robot-text",
        ROBOT,
        "--elapsed",
        "3.3",
        "--user-text",
        "yeah okay sure",
        "--backchannel-max-words",
        "3",
        "--json",
    ]));
    assert_eq!(three["strategy"], "continue");
    let alias = stdout_json(&run(&[
        "classify",
        "--robot-text",
        ROBOT,
        "--elapsed",
        "3.3",
        "--user-text",
        "lunar hold on",
        "--wakeword",
        "lunar",
        "--json",
    ]));
    assert_eq!(alias["decided_by"], "rule");
    let wrap = stdout_json(&run(&[
        "classify",
        "--robot-text",
        ROBOT,
        "--elapsed",
        "2.0",
        "--user-text",
        "no we need water first",
        "--wrap-up-before",
        "1.5",
        "--json",
    ]));
    assert_eq!(wrap["strategy"], "yield-immediately");
    let empty = stdout_json(&run(&[
        "classify",
        "--classifier",
        "rules",
        "--robot-text",
        ROBOT,
        "--elapsed",
        "3.0",
        "--user-text",
        "",
        "--json",
    ]));
    assert_eq!(
        (empty["strategy"].as_str(), empty["decided_by"].as_str()),
        (Some("ignore"), Some("rule")),
        "no words: the robot keeps talking"
    );
}

#[test]
fn classify_huge_transcript_is_decided() {
    let long = "and then we could maybe also think about the water ".repeat(1000); // 10,000 words
    let v = stdout_json(&run(&[
        "classify",
        "--classifier",
        "rules",
        "--robot-text",
        ROBOT,
        "--elapsed",
        "3.0",
        "--user-text",
        &long,
        "--json",
    ]));
    assert_eq!(v["user_words"], 10_000);
    assert!(v["strategy"].is_string());
}

#[test]
fn eval_json_on_fixture() {
    let v = stdout_json(&run(&["eval", "--data", "tests/fixtures/cases.jsonl", "--classifier", "rules", "--json"]));
    for key in ["n", "accuracy", "macro_f1", "per_class", "confusion", "policy_success", "stop_detection", "latency_ms"]
    {
        assert!(v.get(key).is_some(), "missing {key}");
    }
    assert_eq!(v["n"], 16);
    assert_eq!(v["accuracy"].as_f64().unwrap(), 15.0 / 16.0);
    assert_eq!(v["confusion"]["labels"][3], "disruptive");
    assert_eq!(v["confusion"]["matrix"][2], serde_json::json!([0, 0, 2, 1]));
    let ps = &v["policy_success"];
    assert_eq!(ps["model"].as_f64().unwrap(), 1.0);
    assert_eq!(ps["ignore"].as_f64().unwrap(), 7.0 / 16.0);
    assert_eq!(ps["always_yield"].as_f64().unwrap(), 10.0 / 16.0);
    assert_eq!(v["stop_detection"]["recall"].as_f64().unwrap(), 1.0);
    assert_eq!(v["per_class"]["cooperative-clarification"]["support"], 3);
    assert!(v["latency_ms"]["p50"].as_f64().unwrap() > 0.0);
    assert_eq!(v["per_setting"]["cooking-coach"]["n"], 9);
}

#[test]
fn eval_writes_one_prediction_per_case() {
    let out = temp_file("predictions.jsonl", b"stale");
    let path = out.to_str().unwrap();
    let args =
        ["eval", "--data", "tests/fixtures/cases.jsonl", "--classifier", "rules", "--json", "--predictions", path];
    let v = stdout_json(&run(&args));
    assert!(v.get("predictions").is_none(), "the rows are not in the report");
    let rows: Vec<Value> =
        std::fs::read_to_string(&out).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(rows.len(), 16);
    let cases: Vec<Value> = std::fs::read_to_string(root().join("tests/fixtures/cases.jsonl"))
        .unwrap()
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let mut right = 0;
    for (row, case) in rows.iter().zip(&cases) {
        assert_eq!(row["id"], case["id"]);
        assert_eq!(row["label"], case["label"]);
        let probs: Vec<f64> = row["probs"].as_array().unwrap().iter().map(|p| p.as_f64().unwrap()).collect();
        assert_eq!(probs.len(), 4);
        assert!((probs.iter().sum::<f64>() - 1.0).abs() < 1e-5, "{row}");
        right += (row["label"] == row["predicted"]) as usize;
    }
    // the same 15 of 16 as the report's accuracy
    assert_eq!(right, 15);
    // an unwritable path is bad input naming the flag
    assert_bad_input(
        &run(&[
            "eval",
            "--data",
            "tests/fixtures/cases.jsonl",
            "--classifier",
            "rules",
            "--predictions",
            "no/such/dir/p.jsonl",
        ]),
        "--predictions",
    );
}

/// Actions of a replayed script, one word each ("resume_from:12", "speak:wrap-up"), with the
/// strategies decided ("|continue").
fn action_sequence(script: &str) -> Vec<String> {
    let out = run(&["simulate", script, "--json", "--classifier", "rules"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .filter_map(|l| {
            let v: Value = serde_json::from_str(l).unwrap();
            match v["type"].as_str()? {
                "decided" => Some(format!("|{}", v["strategy"].as_str()?)),
                "action" => Some(match v["action"].as_str()? {
                    "resume_from" => format!("resume_from:{}", v["word"]),
                    "speak" => format!("speak:{}", v["purpose"].as_str()?),
                    a => a.to_string(),
                }),
                _ => None,
            }
        })
        .collect()
}

#[test]
fn simulate_desert_survival_exact_actions() {
    let want = [
        "|continue", // "okay": a backchannel, the robot never stopped
        "pause_speech",
        "|ack-and-wrap-up",
        "speak:wrap-up",
        "yield", // "no no we need water first" at 1.5 s
        "pause_speech",
        "|clarify-and-continue",
        "speak:clarification",
        "resume_from:12", // "why leave it off"
        "pause_speech",
        "|yield-immediately",
        "yield",
        "speak:new-response", // "Luna ..." on a partial
        "|finish-up",         // 1.33 s left
    ];
    assert_eq!(action_sequence("data/sessions/desert-survival.json"), want);
}

#[test]
fn simulate_cooking_coach_exact_actions() {
    let want = [
        "pause_speech",
        "|ack-and-continue",
        "nod",
        "speak:acknowledgement",
        "resume_from:19", // "thirty seconds"
        "pause_speech",
        "|ack-and-continue",
        "nod",
        "speak:acknowledgement",
        "resume_from:8", // long agreement
        "pause_speech",
        "|yield-immediately",
        "yield",
        "speak:new-response", // disruptive after 5 s
        "|ignore",            // "mm" 0.4 s into the turn
    ];
    assert_eq!(action_sequence("data/sessions/cooking-coach.json"), want);
}

#[test]
fn simulate_readable_timeline() {
    let out = run(&["simulate", "data/sessions/desert-survival.json", "--classifier", "rules"]);
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.contains("speak (WrapUp): \"Let me finish my thought."), "{text}");
    assert!(text.contains("DETECT    wakeword \"luna\""));
}

#[test]
fn simulate_with_the_shipped_student_decides_every_interruption() {
    for script in ["data/sessions/desert-survival.json", "data/sessions/cooking-coach.json"] {
        let out = run(&["simulate", script, "--json"]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let lines: Vec<Value> =
            String::from_utf8(out.stdout).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
        let overlaps = lines.iter().filter(|v| v["detected"] == "overlap").count();
        let decided: Vec<&Value> = lines.iter().filter(|v| v["type"] == "decided").collect();
        assert_eq!(decided.len(), overlaps, "{script}: one decision per overlap");
        assert!(decided.iter().any(|d| d["decided_by"] == "student"), "{script}");
        // the rules still decide wakewords and the finish-up window
        assert!(decided.iter().any(|d| d["decided_by"] == "rule"), "{script}");
    }
}

#[test]
fn classify_with_the_shipped_student() {
    let v =
        stdout_json(&run(&["classify", "--robot-text", ROBOT, "--elapsed", "3.3", "--user-text", "okay", "--json"]));
    assert_eq!(v["decided_by"], "student");
    let sum: f64 = v["probs"].as_object().unwrap().values().map(|p| p.as_f64().unwrap()).sum();
    assert!((sum - 1.0).abs() < 1e-4);
    let missing = run(&[
        "classify",
        "--robot-text",
        ROBOT,
        "--elapsed",
        "3.3",
        "--user-text",
        "okay",
        "--model",
        "no/such/model",
    ]);
    assert_bad_input(&missing, "no/such/model/config.json");
}

fn assert_bad_input(out: &Output, names: &str) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "stderr: {err}");
    assert!(err.contains(names), "error should name {names:?}: {err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn bad_case_files_exit_2_naming_file_line_and_field() {
    let good = r#"{"id":"a","robot_text":"one two three","elapsed_s":1,"user_text":"u","label":"disruptive"}"#;
    let malformed = temp_file("malformed.jsonl", format!("{good}\n{{\"id\": \"b\", \n").as_bytes());
    assert_bad_input(
        &run(&["eval", "--classifier", "rules", "--data", malformed.to_str().unwrap()]),
        "malformed.jsonl:2: not valid JSON",
    );
    let missing = temp_file("missing.jsonl", br#"{"id":"a","robot_text":"one two","user_text":"u"}"#);
    assert_bad_input(
        &run(&["eval", "--data", missing.to_str().unwrap()]),
        "missing.jsonl:1: field `elapsed_s`: missing",
    );
    let negative = temp_file("negative.jsonl", br#"{"id":"a","robot_text":"one two","elapsed_s":-2,"user_text":"u"}"#);
    assert_bad_input(
        &run(&["eval", "--classifier", "rules", "--data", negative.to_str().unwrap()]),
        "field `elapsed_s`",
    );
    let mut bytes = good.as_bytes().to_vec();
    bytes.extend_from_slice(b"\n{\"id\":\"b\",\"user_text\":\"\xc3\x28\"}\n");
    let binary = temp_file("binary.jsonl", &bytes);
    assert_bad_input(
        &run(&["eval", "--classifier", "rules", "--data", binary.to_str().unwrap()]),
        "binary.jsonl:2: not valid UTF-8",
    );
    let unlabelled =
        temp_file("unlabelled.jsonl", br#"{"id":"q7","robot_text":"one two","elapsed_s":1,"user_text":"u"}"#);
    assert_bad_input(
        &run(&["eval", "--classifier", "rules", "--data", unlabelled.to_str().unwrap()]),
        "\"q7\" has no label",
    );
    assert_bad_input(&run(&["eval", "--classifier", "rules", "--data", "no/such/file.jsonl"]), "no/such/file.jsonl");
    let empty = temp_file("empty.jsonl", b"");
    assert_bad_input(&run(&["eval", "--classifier", "rules", "--data", empty.to_str().unwrap()]), "empty.jsonl");
}

#[test]
fn eval_under_asr_noise_is_seeded() {
    let args = ["eval", "--classifier", "rules", "--data", "data/dev.jsonl", "--json", "--noise", "0.3"];
    let a = stdout_json(&run(&args));
    let b = stdout_json(&run(&args));
    assert_eq!(a["confusion"], b["confusion"], "same seed, same noise");
    let clean = stdout_json(&run(&["eval", "--classifier", "rules", "--data", "data/dev.jsonl", "--json"]));
    assert!(a["macro_f1"].as_f64().unwrap() < clean["macro_f1"].as_f64().unwrap() - 0.05, "noise hurts the rules");
    assert_bad_input(&run(&["eval", "--classifier", "rules", "--data", "data/dev.jsonl", "--noise", "1.5"]), "--noise");
}

#[test]
fn bad_arguments_exit_2() {
    assert_bad_input(
        &run(&["classify", "--classifier", "rules", "--robot-text", ROBOT, "--elapsed", "NaN", "--user-text", "x"]),
        "--elapsed",
    );
    assert_bad_input(
        &run(&["classify", "--classifier", "rules", "--robot-text", ROBOT, "--elapsed", "-1", "--user-text", "x"]),
        "--elapsed",
    );
    assert_bad_input(
        &run(&[
            "classify",
            "--classifier",
            "rules",
            "--robot-text",
            ROBOT,
            "--elapsed",
            "1",
            "--user-text",
            "x",
            "--said-words",
            "99",
        ]),
        "--said-words",
    );
    assert_bad_input(
        &run(&["classify", "--classifier", "rules", "--robot-text", "  ", "--elapsed", "1", "--user-text", "x"]),
        "--robot-text",
    );
    assert_bad_input(
        &run(&["classify", "--classifier", "rules", "--robot-text", ROBOT, "--user-text", "x"]),
        "--elapsed",
    );
    assert_bad_input(&run(&["frobnicate"]), "frobnicate");
    let bad_script = temp_file(
        "script.json",
        br#"{"turns": [{"robot": "hi there", "user": [{"at": -1, "duration_s": 1, "text": "x"}]}]}"#,
    );
    assert_bad_input(&run(&["simulate", bad_script.to_str().unwrap()]), "script.json");
    let not_json = temp_file("notjson.json", b"\xff\xfe");
    assert_bad_input(&run(&["simulate", not_json.to_str().unwrap()]), "notjson.json");
}

#[cfg(unix)]
#[test]
fn non_utf8_argument_exit_2() {
    use std::os::unix::ffi::OsStrExt;
    let arg = std::ffi::OsStr::from_bytes(b"\xff\xfe");
    let out = bin()
        .args(["classify", "--robot-text"])
        .arg(arg)
        .args(["--elapsed", "1", "--user-text", "x"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(!String::from_utf8_lossy(&out.stderr).contains("panicked"));
}
