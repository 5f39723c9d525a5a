//! `bargein serve`: the JSON Lines protocol over stdin/stdout, TCP and a Unix socket, a burst of
//! 10,000 events answered in order, bad lines (not JSON, unknown event, missing fields, a 2 MB
//! line) answered with errors while the process lives on, and the Python replay client giving
//! the same timeline as `bargein simulate`.

use serde_json::{json, Value};
use std::io::{BufRead, BufReader, Write};
use std::path::PathBuf;
use std::process::{Child, ChildStdout, Command, Stdio};
use std::time::Instant;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn spawn(args: &[&str]) -> Child {
    Command::new(env!("CARGO_BIN_EXE_bargein"))
        .arg("serve")
        .args(args)
        .current_dir(root())
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("binary runs")
}

fn read_json(r: &mut impl BufRead) -> Value {
    let mut line = String::new();
    assert!(r.read_line(&mut line).unwrap() > 0, "stream ended early");
    serde_json::from_str(&line).unwrap_or_else(|e| panic!("reply is not JSON ({e}): {line}"))
}

const TEXT: &str = "Now add the garlic to the pan. Keep the heat at medium, and stir it for about thirty seconds, until it smells nutty and turns pale gold.";

/// One conversation turn's events, starting at `t0`: the robot speaks, the user cuts in.
fn turn_events(t0: f64, user: &str) -> Vec<Value> {
    vec![
        json!({"v": 1, "event": "robot_turn_started", "t": t0, "text": TEXT}),
        json!({"v": 1, "event": "tts_progress", "t": t0 + 1.0, "word": 3}),
        json!({"v": 1, "event": "user_speech_started", "t": t0 + 3.0}),
        json!({"v": 1, "event": "asr_partial", "t": t0 + 3.25, "text": user.split(' ').next().unwrap()}),
        json!({"v": 1, "event": "user_speech_ended", "t": t0 + 3.8}),
        json!({"v": 1, "event": "asr_final", "t": t0 + 4.1, "text": user}),
        json!({"v": 1, "event": "tick", "t": t0 + 5.0}),
        json!({"v": 1, "event": "robot_turn_finished", "t": t0 + 12.0}),
        json!({"v": 1, "event": "tick", "t": t0 + 13.0}),
        json!({"v": 1, "event": "tick", "t": t0 + 14.0}),
    ]
}

#[test]
fn burst_of_10000_events_answered_in_order_and_bad_lines_get_errors() {
    let mut child = spawn(&["--classifier", "student"]);
    let mut stdin = child.stdin.take().unwrap();
    let mut out: BufReader<ChildStdout> = BufReader::new(child.stdout.take().unwrap());
    let ready = read_json(&mut out);
    assert_eq!((ready["v"].as_u64(), ready["type"].as_str()), (Some(1), Some("ready")), "{ready}");
    assert_eq!(ready["classifier"], "student");

    // 10,000 events: 1,000 turns of 10 events, users alternating four kinds of interruption
    let users = ["yeah", "thirty seconds", "actually can we skip the sauce tonight", "chef stop"];
    let mut lines = Vec::new();
    for k in 0..1000 {
        for e in turn_events(k as f64 * 20.0, users[k % users.len()]) {
            lines.push(e.to_string());
        }
    }
    // bad lines after the burst, each with the error code it must get
    let huge = format!("{{\"event\":\"asr_final\",\"t\":1e9,\"text\":\"{}\"}}", "a".repeat(2 << 20));
    let bad: Vec<(String, &str)> = vec![
        ("this is not json".into(), "bad_json"),
        (r#"{"v":1,"event":"dance","t":1e9}"#.into(), "unknown_event"),
        (r#"{"v":1,"event":"asr_final","t":1e9}"#.into(), "bad_event"),
        (r#"{"v":1,"t":1e9}"#.into(), "bad_event"),
        (huge, "too_long"),
        ("\u{1F600} not an object either".into(), "bad_json"),
        (r#"{"v":1,"event":"tick","t":5.0}"#.into(), "session"),
    ];
    let n_burst = lines.len();
    assert_eq!(n_burst, 10_000);
    let mut all = lines.clone();
    all.extend(bad.iter().map(|(l, _)| l.clone()));
    all.push(json!({"v": 1, "id": "last", "event": "tick", "t": 1e9 + 1.0}).to_string());
    let total = all.len();
    let started = Instant::now();
    let writer = std::thread::spawn(move || {
        for l in &all {
            stdin.write_all(l.as_bytes()).unwrap();
            stdin.write_all(b"\n").unwrap();
        }
        drop(stdin); // end of input: the server answers the rest and exits
    });
    let mut replies = Vec::with_capacity(total);
    for _ in 0..total {
        replies.push(read_json(&mut out));
    }
    let burst_s = started.elapsed().as_secs_f64();
    writer.join().unwrap();
    let status = child.wait().unwrap();
    assert!(status.success(), "serve exits 0 at end of input");
    let mut rest = String::new();
    std::io::Read::read_to_string(&mut out, &mut rest).unwrap();
    assert!(rest.is_empty(), "one reply per line, nothing more: {rest}");
    eprintln!(
        "serve burst: {total} lines ({n_burst} events) answered in {burst_s:.3} s ({:.0} lines/s)",
        total as f64 / burst_s
    );

    for (i, r) in replies.iter().enumerate() {
        assert_eq!(r["v"], 1, "{r}");
        assert_eq!(r["line"].as_u64(), Some(i as u64 + 1), "reply {i} out of order: {r}");
    }
    // every burst event was accepted, and every turn decided the same way each time round
    let mut per_kind: Vec<Option<Vec<String>>> = vec![None; users.len()];
    for (k, turn) in replies[..n_burst].chunks(10).enumerate() {
        let mut actions = Vec::new();
        for r in turn {
            assert_eq!(r["type"], "steps", "{r}");
            for s in r["steps"].as_array().unwrap() {
                if let Some(a) = s["action"].as_str() {
                    actions.push(a.to_string());
                }
            }
        }
        let slot = &mut per_kind[k % users.len()];
        match slot {
            None => *slot = Some(actions),
            Some(first) => assert_eq!(first, &actions, "turn {k} ({})", users[k % users.len()]),
        }
    }
    let stop = per_kind[3].as_ref().unwrap();
    assert_eq!(stop.first().map(String::as_str), Some("pause_speech"), "a wakeword pauses at once: {stop:?}");
    assert!(stop.contains(&"yield".to_string()), "{stop:?}");
    let backchannel = per_kind[0].as_ref().unwrap();
    assert!(
        !backchannel.contains(&"yield".to_string()),
        "a backchannel does not make the robot yield: {backchannel:?}"
    );
    for ((_, code), r) in bad.iter().zip(&replies[n_burst..]) {
        assert_eq!(r["type"], "error", "{r}");
        assert_eq!(r["code"].as_str(), Some(*code), "{r}");
        assert!(!r["message"].as_str().unwrap().is_empty());
    }
    let last = replies.last().unwrap();
    assert_eq!(
        (last["type"].as_str(), last["id"].as_str()),
        (Some("steps"), Some("last")),
        "alive after bad lines: {last}"
    );
}

#[test]
fn tcp_and_unix_socket_connections_each_get_a_session() {
    let mut child = spawn(&["--classifier", "rules", "--tcp", "127.0.0.1:0"]);
    let mut out = BufReader::new(child.stdout.take().unwrap());
    let listening = read_json(&mut out);
    let addr = listening["tcp"].as_str().expect("listening line names the address").to_string();
    let talk = |s: std::net::TcpStream| {
        let mut w = s.try_clone().unwrap();
        let mut r = BufReader::new(s);
        assert_eq!(read_json(&mut r)["type"], "ready");
        let events = turn_events(0.0, "chef stop");
        let mut actions = Vec::new();
        for e in &events {
            writeln!(w, "{e}").unwrap();
            let reply = read_json(&mut r);
            assert_eq!(reply["type"], "steps", "{reply}");
            actions.extend(
                reply["steps"].as_array().unwrap().iter().filter_map(|s| s["action"].as_str().map(String::from)),
            );
        }
        writeln!(w, "{{oops").unwrap();
        assert_eq!(read_json(&mut r)["code"], "bad_json");
        actions
    };
    // two connections at once: separate sessions (each starts at t = 0)
    let a = std::net::TcpStream::connect(&addr).unwrap();
    let b = std::net::TcpStream::connect(&addr).unwrap();
    let (ra, rb) = (std::thread::spawn(move || talk(a)), std::thread::spawn(move || talk(b)));
    let (ra, rb) = (ra.join().unwrap(), rb.join().unwrap());
    assert_eq!(ra, rb);
    assert_eq!(ra.first().map(String::as_str), Some("pause_speech"), "{ra:?}");
    child.kill().unwrap();
    child.wait().unwrap();

    #[cfg(unix)]
    {
        let dir = std::env::temp_dir().join(format!("bargein-sock-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let sock = dir.join("serve.sock");
        let mut child = spawn(&["--classifier", "rules", "--unix", sock.to_str().unwrap()]);
        let mut out = BufReader::new(child.stdout.take().unwrap());
        assert_eq!(read_json(&mut out)["unix"], sock.to_str().unwrap());
        let s = std::os::unix::net::UnixStream::connect(&sock).unwrap();
        let mut w = s.try_clone().unwrap();
        let mut r = BufReader::new(s);
        assert_eq!(read_json(&mut r)["type"], "ready");
        writeln!(w, "{}", turn_events(0.0, "yeah")[0]).unwrap();
        let reply = read_json(&mut r);
        assert_eq!((reply["type"].as_str(), reply["line"].as_u64()), (Some("steps"), Some(1)), "{reply}");
        child.kill().unwrap();
        child.wait().unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

#[test]
fn replay_client_gives_the_same_timeline_as_simulate() {
    let script = "data/sessions/cooking-coach.json";
    let bin = env!("CARGO_BIN_EXE_bargein");
    for classifier in ["student", "rules"] {
        let client = Command::new("python3")
            .arg("examples/replay_client.py")
            .arg(script)
            .args(["--bargein", bin, "--classifier", classifier, "--json"])
            .current_dir(root())
            .output()
            .expect("python3 runs (install python3)");
        assert!(client.status.success(), "replay_client failed: {}", String::from_utf8_lossy(&client.stderr));
        let sim = Command::new(bin)
            .args(["simulate", script, "--json", "--classifier", classifier])
            .current_dir(root())
            .output()
            .unwrap();
        assert!(sim.status.success(), "{}", String::from_utf8_lossy(&sim.stderr));
        let parse = |b: &[u8]| -> Vec<Value> {
            String::from_utf8_lossy(b).lines().map(|l| serde_json::from_str(l).unwrap()).collect()
        };
        let (ours, theirs) = (parse(&client.stdout), parse(&sim.stdout));
        assert!(theirs.len() >= 10, "{classifier}: a real timeline ({} steps)", theirs.len());
        assert_eq!(ours, theirs, "{classifier}: serve + replay_client vs simulate");
        let actions = ours.iter().filter(|s| s["type"] == "action").count();
        assert!(actions >= 4, "{classifier}: {actions} actions");
    }
    // the readable timeline
    let client = Command::new("python3")
        .args(["examples/replay_client.py", script, "--bargein", bin])
        .current_dir(root())
        .output()
        .unwrap();
    assert!(client.status.success());
    let text = String::from_utf8_lossy(&client.stdout);
    assert!(text.starts_with("# Cooking coach"), "{text}");
    assert!(text.contains("DECIDE") && text.contains("ACTION"), "{text}");
}

#[test]
fn session_config_file_sets_the_robot_name_and_bad_files_are_named() {
    let dir = std::env::temp_dir().join(format!("bargein-serve-cfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("session.json");
    std::fs::write(&cfg, r#"{"detect": {"robot_names": ["Chef"], "stop_words": ["stop"], "asr_spellings": []}}"#)
        .unwrap();
    let run = |args: &[&str], name: &str| -> Vec<String> {
        let mut child = spawn(args);
        let mut stdin = child.stdin.take().unwrap();
        for e in turn_events(0.0, name) {
            writeln!(stdin, "{e}").unwrap();
        }
        drop(stdin);
        let out = child.wait_with_output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let lines: Vec<Value> =
            String::from_utf8_lossy(&out.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
        assert_eq!(lines.len(), 11, "ready + one reply per event");
        lines[1..]
            .iter()
            .flat_map(|r| r["steps"].as_array().unwrap().clone())
            .filter_map(|s| s["detected"].as_str().map(String::from))
            .collect()
    };
    let with_cfg = run(&["--classifier", "rules", "--session-config", cfg.to_str().unwrap()], "chef wait a moment");
    assert!(with_cfg.contains(&"wakeword".to_string()), "Chef is the robot's name here: {with_cfg:?}");
    let without = run(&["--classifier", "rules"], "chef wait a moment");
    assert!(!without.contains(&"wakeword".to_string()), "the default name is Luna: {without:?}");

    std::fs::write(&cfg, r#"{"hold_s": "long"}"#).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_bargein"))
        .args(["serve", "--classifier", "rules", "--session-config", cfg.to_str().unwrap()])
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("session.json") && err.contains("expected f64"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn latency_client_runs_and_reports_quantiles() {
    let out = Command::new("python3")
        .args(["examples/serve_latency.py", "--bargein", env!("CARGO_BIN_EXE_bargein"), "--turns", "5"])
        .current_dir(root())
        .output()
        .expect("python3 runs (install python3)");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["turns"], 5);
    for k in ["decision_ms", "other_event_ms"] {
        let (p50, p99) = (v[k]["p50"].as_f64().unwrap(), v[k]["p99"].as_f64().unwrap());
        assert!(p50 > 0.0 && p99 >= p50, "{k}: {v}");
    }
}
