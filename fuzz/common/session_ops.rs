//! The session fuzz target's input decoding, shared with the regression tests
//! (tests/fuzz_regressions.rs includes this file).
//! 3 bytes an event: kind, time step (250 NaN, 251 infinity, 252-255 back 1.5 s), argument;
//! kind 8 is a poll (even argument) or 20 ms of audio (odd argument).

use bargein::classify::RulesClassifier;
use bargein::session::{Event, Session, SessionConfig};

const TEXTS: [&str; 6] = [
    "Great! The flashlight is now on our list. Next, I suggest the parachute. It can be a shelter.",
    "Okay.",
    "",
    "We need water first, at least two litres a day; then shade, then signals, then food.",
    "Luna",
    "stop stop",
];
const USER: [&str; 8] = ["yeah", "luna wait", "what?", "no, water first", "", "mm-hm", "the mirror?", "stop"];

/// Decodes `data` into session events (3 bytes each: kind, time step, argument) and feeds them.
pub fn run(data: &[u8]) {
    let mut s = Session::new(SessionConfig::default(), Box::new(RulesClassifier));
    let mut t = 0.0f64;
    for op in data.chunks(3) {
        let [kind, dt, arg] = [op[0], *op.get(1).unwrap_or(&0), *op.get(2).unwrap_or(&0)];
        t += match dt {
            250 => f64::NAN,
            251 => f64::INFINITY,
            252..=255 => -1.5, // time goes back
            d => d as f64 / 40.0,
        };
        let text = |i: u8| USER[i as usize % USER.len()].to_string();
        let ev = match kind % 9 {
            0 => Event::RobotTurnStarted {
                t,
                text: TEXTS[arg as usize % TEXTS.len()].into(),
                word_times: if arg & 0x80 != 0 { Some(vec![0.0, 0.3, 0.2]) } else { None },
                end_s: None,
            },
            1 => Event::TtsProgress { t, word: arg as usize },
            2 => Event::UserSpeechStarted { t },
            3 => Event::UserSpeechEnded { t },
            4 => Event::AsrPartial { t, text: text(arg) },
            5 => Event::AsrFinal { t, text: text(arg) },
            6 => Event::RobotTurnFinished { t },
            7 => Event::Tick { t },
            _ if arg & 1 == 1 => {
                // 20 ms of microphone audio: silence, a tone or clipping noise, at one of two rates
                let rate = if arg & 2 == 0 { 16_000 } else { 48_000 };
                let n = rate as usize / 50;
                let amp = (arg >> 2) as f32 / 16.0;
                let samples = (0..n).map(|i| amp * ((i as f32) * 0.07 * (1 + (arg >> 4)) as f32).sin()).collect();
                Event::Audio { t, rate, samples }
            }
            _ => {
                let _ = s.poll(t);
                continue;
            }
        };
        if s.handle(ev).is_err() && t.is_finite() {
            // a refused event leaves the session usable
            t = t.max(0.0);
        }
        if !t.is_finite() {
            t = 0.0;
        }
    }
}
