//! The session's microphone path: audio chunks in, the VAD's onsets and ends as overlaps, and
//! the acoustic summary handed to the student.

use bargein::classify::StudentClassifier;
use bargein::features::audio::read_wav;
use bargein::session::{Detected, Event, Session, SessionConfig, SessionError, Step};

const ROBOT: &str = "A mirror can flash a signal to a plane more than twenty miles away, so it is worth its weight many times over, and it weighs almost nothing.";
const ONSET_IN_CLIP: f64 = 0.7422675736961452; // tests/fixtures/audio/rendered.jsonl, fx-03

fn student() -> Box<StudentClassifier> {
    Box::new(StudentClassifier::load(concat!(env!("CARGO_MANIFEST_DIR"), "/models/default")).unwrap())
}

/// Feeds fx-03.wav (48 kHz) from host time `t0` in 20 ms chunks; returns every step with its time.
fn feed(s: &mut Session, t0: f64) -> Vec<Step> {
    let audio = read_wav(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/audio/fx-03.wav")).unwrap();
    assert_eq!(audio.rate, 48_000);
    let mut steps = Vec::new();
    for (k, chunk) in audio.samples.chunks(960).enumerate() {
        let t = t0 + k as f64 * 0.02;
        steps.extend(s.handle(Event::Audio { t, rate: 48_000, samples: chunk.to_vec() }).unwrap());
    }
    steps
}

/// (step time, onset) of each overlap, the onset in host time.
fn overlap_times(steps: &[Step]) -> Vec<(f64, f64)> {
    steps
        .iter()
        .filter_map(|s| match s {
            Step::Detected { t, what: Detected::Overlap { elapsed_s, .. } } => Some((*t, *elapsed_s)),
            _ => None,
        })
        .collect()
}

#[test]
fn audio_chunks_find_the_overlap_and_feed_the_student() {
    let mut s = Session::new(SessionConfig::default(), student());
    s.handle(Event::RobotTurnStarted { t: 0.0, text: ROBOT.into(), word_times: None, end_s: None }).unwrap();
    let steps = feed(&mut s, 2.9);
    let onsets = overlap_times(&steps);
    assert_eq!(onsets.len(), 1, "{steps:?}");
    let want = 2.9 + ONSET_IN_CLIP; // the turn began at 0, so elapsed = host time
    let (noticed, onset) = onsets[0];
    // the streaming path finds the onset the offline VAD finds on the whole clip (80 ms after
    // the true onset on this clip: robot crosstalk only 10 dB below the user)
    let audio = read_wav(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/audio/fx-03.wav")).unwrap();
    let s16 = bargein::features::audio::resample_to_16k(&audio.samples, audio.rate).unwrap();
    let offline = bargein::pipeline::audio_input(&s16, &Default::default(), None).unwrap();
    assert!(
        (onset - (2.9 + offline.onset_s)).abs() < 0.011,
        "streaming {onset} s, offline {} s",
        2.9 + offline.onset_s
    );
    assert!((onset - want).abs() < 0.1, "onset at {onset} s, speech began at {want} s");
    assert!(noticed >= onset && noticed - onset < 0.3, "noticed at {noticed} s");
    // the user held the floor long enough for the robot to pause and listen
    assert!(steps.iter().any(|st| matches!(st, Step::Detected { what: Detected::Hold, .. })));
    let last = 2.9 + 2.1;
    let decided = s.handle(Event::AsrFinal { t: last, text: "twenty miles?".into() }).unwrap();
    let with_audio = decided
        .iter()
        .find_map(|st| if let Step::Decided { decision, .. } = st { Some(decision.clone()) } else { None })
        .unwrap();
    // the same interruption without audio: the student's confidence differs, so the summary reached it
    let mut s2 = Session::new(SessionConfig::default(), student());
    s2.handle(Event::RobotTurnStarted { t: 0.0, text: ROBOT.into(), word_times: None, end_s: None }).unwrap();
    s2.handle(Event::UserSpeechStarted { t: onset }).unwrap();
    s2.handle(Event::UserSpeechEnded { t: 4.6 }).unwrap();
    let text_only = s2.handle(Event::AsrFinal { t: last, text: "twenty miles?".into() }).unwrap();
    let text_only = text_only
        .iter()
        .find_map(|st| if let Step::Decided { decision, .. } = st { Some(decision.clone()) } else { None })
        .unwrap();
    assert_eq!(with_audio.said_words, text_only.said_words);
    assert_eq!(with_audio.intent, text_only.intent);
    assert!(
        (with_audio.confidence.unwrap() - text_only.confidence.unwrap()).abs() > 1e-4,
        "{with_audio:?} {text_only:?}"
    );
}

#[test]
fn bad_audio_is_refused_and_the_stream_goes_on() {
    let mut s = Session::new(SessionConfig::default(), student());
    s.handle(Event::RobotTurnStarted { t: 0.0, text: ROBOT.into(), word_times: None, end_s: None }).unwrap();
    let bad = s.handle(Event::Audio { t: 0.1, rate: 5, samples: vec![0.0; 10] }).unwrap_err();
    assert!(matches!(bad, SessionError::BadAudio(_)), "{bad}");
    let long = s.handle(Event::Audio { t: 0.1, rate: 16_000, samples: vec![0.0; 16_000 * 11] }).unwrap_err();
    assert!(long.to_string().contains("longer than 10 s"), "{long}");
    s.handle(Event::Audio { t: 0.1, rate: 16_000, samples: vec![f32::NAN; 320] }).unwrap();
    let other = s.handle(Event::Audio { t: 0.12, rate: 8_000, samples: vec![0.0; 160] }).unwrap_err();
    assert!(other.to_string().contains("one rate per session"), "{other}");
    assert!(s.handle(Event::Audio { t: 0.12, rate: 16_000, samples: vec![0.0; 320] }).unwrap().is_empty());
}
