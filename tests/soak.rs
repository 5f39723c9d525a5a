//! Soak: a long simulated conversation through the real-time session and through the `serve`
//! line protocol, with microphone audio in 20 ms chunks and event times advanced by the test.
//! Memory must stay flat, every interruption must get exactly one decision, and the decision
//! latency is reported.
//!
//! `cargo test --release --test soak -- --nocapture` runs a simulated hour (about 10 s of wall
//! time here) and prints the figures the README reports; `BARGEIN_SOAK_MINUTES=N` changes it.

use bargein::classify::StudentClassifier;
use bargein::features::audio::{read_wav, resample_to_16k};
use bargein::serve::{Connection, SharedClassifier};
use bargein::session::{Detected, Event, Session, SessionConfig, Step};
use rand::{Rng, SeedableRng};
use std::sync::Arc;
use std::time::Instant;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");
const RATE: u32 = 16_000;
const CHUNK: usize = 320; // 20 ms

const ROBOT: [&str; 8] = [
    "Great! The flashlight is now on our list. Next, I suggest the parachute. It can be used as a shelter and for signaling.",
    "A mirror can flash a signal to a plane more than twenty miles away, so it is worth its weight many times over.",
    "Now add the garlic and stir it for about thirty seconds, until it smells nutty but before it turns brown.",
    "Then let's talk about the pistol. Honestly, I would leave it off. In a survival case like ours, rescue is far more likely.",
    "Your next appointment is on Thursday at ten, with Doctor Patel, on the third floor of the east building.",
    "Okay.",
    "I think we should walk at night, when it is cooler, and rest in the shade during the hottest hours.",
    "The museum's east wing holds the Dutch paintings; the west wing, the sculpture garden and the café.",
];

const SHORT: [&str; 6] =
    ["Sure.", "Got it, thanks.", "Right, next one.", "That makes sense to me.", "Okay, let's see.", "Good choice."];

/// A user utterance: its 16 kHz audio, where speech starts and ends in it, its transcript.
struct Clip {
    samples: Vec<f32>,
    end_s: f64,
    text: String,
}

fn clips() -> Vec<Clip> {
    let manifest = std::fs::read_to_string(format!("{ROOT}/tests/fixtures/audio/rendered.jsonl")).unwrap();
    manifest
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            let a = read_wav(format!("{ROOT}/tests/fixtures/audio/{}", v["audio"].as_str().unwrap())).unwrap();
            Clip {
                samples: resample_to_16k(&a.samples, a.rate).unwrap(),
                end_s: v["render"]["end_s"].as_f64().unwrap(),
                text: v["user_text"].as_str().unwrap().to_string(),
            }
        })
        .collect()
}

/// Peak and current resident memory of this process, MB.
fn rss_mb() -> (f64, f64) {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let field = |name: &str| {
        status
            .lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|k| k.parse::<f64>().ok())
            .map_or(0.0, |kb| kb / 1024.0)
    };
    (field("VmHWM:"), field("VmRSS:"))
}

/// One step of the conversation: an event, or a 20 ms microphone chunk made when it is fed
/// (so that the test's own memory does not grow with the length of the soak).
enum Item {
    Event(Event),
    /// Chunk number `k` of the stream, with the clip (index, host start time) playing in it.
    Chunk {
        k: u64,
        clip: Option<(usize, f64)>,
    },
}

/// The chunk's samples: quiet room noise (about -60 dBFS, a fixed function of the chunk
/// number) plus the clip playing in it.
fn chunk(k: u64, clip: Option<(usize, f64)>, clips: &[Clip]) -> Event {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(k);
    let start = k as i64 * CHUNK as i64;
    let samples = (0..CHUNK as i64)
        .map(|i| {
            let mut x = (rng.random::<f32>() - 0.5) * 0.002;
            if let Some((c, at)) = clip {
                let c = &clips[c].samples;
                let j = start + i - (at * RATE as f64).round() as i64;
                if j >= 0 && (j as usize) < c.len() {
                    x += c[j as usize];
                }
            }
            x
        })
        .collect();
    Event::Audio { t: chunk_time(k), rate: RATE, samples }
}

/// Host time of chunk `k` (the one formula for every time on the chunk grid).
fn chunk_time(k: u64) -> f64 {
    k as f64 * CHUNK as f64 / RATE as f64
}

/// `minutes` of conversation, and the number of interruptions in it.
fn conversation(minutes: f64, clips: &[Clip], seed: u64) -> (Vec<Item>, usize) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut items = Vec::new();
    let mut t = 0.0f64;
    let mut interruptions = 0;
    let end = minutes * 60.0;
    let chunk_s = CHUNK as f64 / RATE as f64;
    let mut mic_k = 0u64; // chunks sent so far: the stream is continuous, its times exact
    let mic = |items: &mut Vec<Item>, upto: f64, clip: Option<(usize, f64)>, mic_k: &mut u64| {
        while chunk_time(*mic_k + 1) <= upto + 1e-9 {
            items.push(Item::Chunk { k: *mic_k, clip });
            *mic_k += 1;
        }
    };
    // other events fall on the chunk grid, after the audio before them
    let grid = |t: f64| chunk_time((t / chunk_s - 1e-6).ceil().max(0.0) as u64);
    while t < end {
        let interrupt = rng.random_bool(0.6);
        let text =
            if interrupt { ROBOT[rng.random_range(0..ROBOT.len())] } else { SHORT[rng.random_range(0..SHORT.len())] };
        let words = text.split_whitespace().count() as f64;
        let dur = words / 3.0;
        t = grid(t);
        mic(&mut items, t, None, &mut mic_k);
        items.push(Item::Event(Event::RobotTurnStarted { t, text: text.into(), word_times: None, end_s: None }));
        if interrupt {
            // an interruption: the clip's speech starts about `at` into the turn
            let ci = rng.random_range(0..clips.len());
            let c = &clips[ci];
            let at = t + rng.random_range(0.5..dur.max(1.0));
            let clip_t = grid((at - 0.75).max(t)); // the clips' speech begins about 0.6-1.1 s in
            let speech_end = clip_t + c.end_s;
            mic(&mut items, clip_t + c.samples.len() as f64 / RATE as f64, Some((ci, clip_t)), &mut mic_k);
            let final_t = grid((speech_end + 0.3).max(chunk_time(mic_k)));
            mic(&mut items, final_t, None, &mut mic_k);
            items.push(Item::Event(Event::AsrFinal { t: final_t, text: c.text.clone() }));
            interruptions += 1;
            t = final_t + 0.5;
        } else {
            let fin = grid(t + dur);
            mic(&mut items, fin, None, &mut mic_k);
            items.push(Item::Event(Event::RobotTurnFinished { t: fin }));
            t = fin + rng.random_range(0.2..0.8);
        }
        if rng.random_bool(0.5) {
            let tick = grid(t);
            mic(&mut items, tick, None, &mut mic_k);
            items.push(Item::Event(Event::Tick { t: tick }));
        }
    }
    (items, interruptions)
}

fn percentile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn minutes() -> f64 {
    std::env::var("BARGEIN_SOAK_MINUTES").ok().and_then(|m| m.parse().ok()).unwrap_or(60.0)
}

/// One test, so that the two soaks run one after the other and each sees only its own memory.
#[test]
fn soak() {
    soak_session_with_audio();
    soak_serve_lines();
}

fn soak_session_with_audio() {
    let minutes = minutes();
    let clips = clips();
    let (items, interruptions) = conversation(minutes, &clips, 7);
    let turns = items.iter().filter(|e| matches!(e, Item::Event(Event::RobotTurnStarted { .. }))).count();
    let chunks = items.iter().filter(|e| matches!(e, Item::Chunk { .. })).count();
    let student = StudentClassifier::load(format!("{ROOT}/models/default")).unwrap();
    let mut s = Session::new(SessionConfig::default(), Box::new(student));
    let started = Instant::now();
    let (mut overlaps, mut decisions, mut finals_with_overlap) = (0usize, 0usize, 0usize);
    let mut latencies = Vec::new();
    let mut rss_at_10 = None;
    let mut open_overlap = false;
    let n = items.len();
    for (i, item) in items.into_iter().enumerate() {
        if i == n / 10 {
            rss_at_10 = Some(rss_mb());
        }
        let ev = match item {
            Item::Event(e) => e,
            Item::Chunk { k, clip } => chunk(k, clip, &clips),
        };
        let is_final = matches!(ev, Event::AsrFinal { .. });
        let t0 = Instant::now();
        let steps = s.handle(ev).unwrap();
        let took = t0.elapsed().as_secs_f64() * 1e3;
        let mut decided_here = 0;
        for st in &steps {
            match st {
                Step::Detected { what: Detected::Overlap { .. }, .. } => {
                    overlaps += 1;
                    open_overlap = true;
                }
                Step::Decided { .. } => {
                    decisions += 1;
                    decided_here += 1;
                    latencies.push(took);
                }
                _ => {}
            }
        }
        if is_final && open_overlap {
            finals_with_overlap += 1;
            assert!(decided_here <= 1, "one decision per interruption");
            open_overlap = false;
        }
        assert!(decided_here <= 1);
    }
    let wall = started.elapsed().as_secs_f64();
    let rss_end = rss_mb();
    let rss_10 = rss_at_10.unwrap_or(rss_end);
    let (p50, p99, max) =
        (percentile(&mut latencies, 0.5), percentile(&mut latencies, 0.99), percentile(&mut latencies, 1.0));
    println!(
        "soak (session): {minutes} simulated min in {wall:.1} s wall; {turns} turns, {interruptions} interruptions, \
         {chunks} audio chunks; {overlaps} overlaps found by the VAD, {decisions} decisions; decision latency \
         p50 {p50:.3} ms, p99 {p99:.3} ms, max {max:.3} ms; peak RSS {:.1} MB at 10%, {:.1} MB at 100% \
         (current {:.1} / {:.1} MB)",
        rss_10.0, rss_end.0, rss_10.1, rss_end.1
    );
    // every interruption was heard and decided once; no decision without an interruption
    assert!(overlaps as f64 >= 0.97 * interruptions as f64, "{overlaps} overlaps for {interruptions} interruptions");
    assert!(overlaps <= interruptions + interruptions / 50, "{overlaps} overlaps for {interruptions} interruptions");
    assert_eq!(decisions, overlaps, "each overlap decided exactly once");
    assert_eq!(finals_with_overlap, decisions);
    // memory stays flat from 10% to the end
    assert!(rss_end.0 - rss_10.0 < 16.0, "peak RSS grew from {:.1} to {:.1} MB", rss_10.0, rss_end.0);
}

fn soak_serve_lines() {
    let minutes = minutes();
    let clips = clips();
    let (items, interruptions) = conversation(minutes, &clips, 11);
    let student = StudentClassifier::load(format!("{ROOT}/models/default")).unwrap();
    let mut c = Connection::new(SharedClassifier(Arc::new(student)), SessionConfig::default());
    let n = items.len();
    let started = Instant::now();
    let (mut decisions, mut errors) = (0usize, 0usize);
    let mut latencies = Vec::new();
    let mut rss_at_10 = None;
    for (i, item) in items.into_iter().enumerate() {
        if i == n / 10 {
            rss_at_10 = Some(rss_mb());
        }
        let ev = match item {
            Item::Event(e) => e,
            Item::Chunk { k, clip } => chunk(k, clip, &clips),
        };
        let line = serde_json::to_string(&ev).unwrap();
        let t0 = Instant::now();
        let reply = c.handle_line(&line);
        let took = t0.elapsed().as_secs_f64() * 1e3;
        let v: serde_json::Value = serde_json::from_str(&reply).unwrap();
        assert_eq!(v["line"].as_u64(), Some(i as u64 + 1), "replies in order");
        if v["type"] == "error" {
            errors += 1;
        }
        let d = v["steps"].as_array().map_or(0, |s| s.iter().filter(|s| s["type"] == "decided").count());
        if d > 0 {
            latencies.push(took);
        }
        decisions += d;
    }
    let wall = started.elapsed().as_secs_f64();
    let rss_end = rss_mb();
    let rss_10 = rss_at_10.unwrap();
    let (p50, p99, max) =
        (percentile(&mut latencies, 0.5), percentile(&mut latencies, 0.99), percentile(&mut latencies, 1.0));
    println!(
        "soak (serve): {minutes} simulated min, {n} lines in {wall:.1} s wall; {interruptions} interruptions, \
         {decisions} decisions; line latency of decisions p50 {p50:.3} ms, p99 {p99:.3} ms, max {max:.3} ms; \
         peak RSS {:.1} MB at 10%, {:.1} MB at 100%",
        rss_10.0, rss_end.0
    );
    assert_eq!(errors, 0);
    assert!(decisions as f64 >= 0.97 * interruptions as f64 && decisions <= interruptions + interruptions / 50);
    assert!(rss_end.0 - rss_10.0 < 16.0, "peak RSS grew from {:.1} to {:.1} MB", rss_10.0, rss_end.0);
}
