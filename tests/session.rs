//! The real-time session, fed event by event with host-given times.

use bargein::classify::{Intent, Role, RulesClassifier};
use bargein::session::{Action, Detected, Event, Session, SessionConfig, SessionError, Step};
use bargein::Strategy;

const TEXT: &str = "Great! The flashlight is now on our list. Next, I suggest the parachute. It can be used as a shelter and for signaling, which matters a lot out here.";

fn session() -> Session {
    Session::new(SessionConfig::default(), Box::new(RulesClassifier))
}

fn start(s: &mut Session, t: f64) {
    let steps = s.handle(Event::RobotTurnStarted { t, text: TEXT.into(), word_times: None, end_s: None }).unwrap();
    assert!(steps.is_empty());
}

fn actions(steps: &[Step]) -> Vec<&'static str> {
    steps
        .iter()
        .filter_map(|st| if let Step::Action { action, .. } = st { Some(action.name()) } else { None })
        .collect()
}

fn decisions(steps: &[Step]) -> Vec<(Strategy, Option<Intent>, bool)> {
    steps
        .iter()
        .filter_map(|st| {
            if let Step::Decided { decision, .. } = st {
                Some((decision.strategy, decision.intent, decision.on_partial))
            } else {
                None
            }
        })
        .collect()
}

#[test]
fn wakeword_on_partial_pauses_and_yields_at_once() {
    let mut s = session();
    start(&mut s, 10.0);
    let on = s.handle(Event::UserSpeechStarted { t: 13.0 }).unwrap();
    assert!(matches!(on[..], [Step::Detected { what: Detected::Overlap { said_words: 9, .. }, .. }]));
    let p = s.handle(Event::AsrPartial { t: 13.2, text: "Luna".into() }).unwrap();
    assert_eq!(actions(&p), ["pause_speech", "yield"]);
    assert_eq!(decisions(&p), [(Strategy::YieldImmediately, Some(Intent::Disruptive), true)]);
    assert!(!s.robot_speaking());
    // later partials and the final make no second decision; the final brings the new response
    assert!(s.handle(Event::AsrPartial { t: 13.5, text: "Luna what about".into() }).unwrap().is_empty());
    s.handle(Event::UserSpeechEnded { t: 14.0 }).unwrap();
    let f = s.handle(Event::AsrFinal { t: 14.3, text: "Luna what about water?".into() }).unwrap();
    assert_eq!(actions(&f), ["speak"]);
    assert!(decisions(&f).is_empty());
    let h = s.history();
    assert_eq!(h[0].role, Role::Robot);
    assert_eq!(h[0].text, "Great! The flashlight is now on our list. Next, [interrupted]");
    assert_eq!(h[1].text, "Luna what about water?");
}

#[test]
fn backchannel_is_decided_without_stopping_the_voice() {
    let mut s = session();
    start(&mut s, 0.0);
    s.handle(Event::UserSpeechStarted { t: 3.3 }).unwrap();
    s.handle(Event::UserSpeechEnded { t: 3.7 }).unwrap();
    let f = s.handle(Event::AsrFinal { t: 3.9, text: "yeah".into() }).unwrap();
    assert_eq!(decisions(&f), [(Strategy::Continue, Some(Intent::Agreement), false)]);
    assert!(actions(&f).is_empty(), "never paused, nothing to resume");
    assert!(s.robot_speaking());
}

#[test]
fn hold_pause_boundary() {
    let mut s = session();
    start(&mut s, 0.0);
    s.handle(Event::UserSpeechStarted { t: 2.0 }).unwrap();
    assert!(actions(&s.handle(Event::Tick { t: 2.59 }).unwrap()).is_empty());
    let at = s.handle(Event::Tick { t: 2.6 }).unwrap();
    assert!(matches!(at[0], Step::Detected { what: Detected::Hold, .. }));
    assert_eq!(actions(&at), ["pause_speech"]);
    assert!(actions(&s.handle(Event::Tick { t: 3.0 }).unwrap()).is_empty(), "pauses once");
    // the resume point is taken at the onset (6 words said), back to the last punctuation mark
    s.handle(Event::UserSpeechEnded { t: 3.1 }).unwrap();
    let f = s.handle(Event::AsrFinal { t: 3.3, text: "mm-hm".into() }).unwrap();
    assert_eq!(decisions(&f)[0].0, Strategy::Continue);
    match &f[1] {
        Step::Action { action: Action::ResumeFrom { word, text }, .. } => {
            assert_eq!(*word, 1, "back to the word after 'Great!'");
            assert!(text.starts_with("The flashlight"));
        }
        other => panic!("expected a resume, got {other:?}"),
    }
}

#[test]
fn no_pause_in_the_finish_up_window_or_too_early() {
    let mut s = session();
    start(&mut s, 0.0);
    // 30 words at 3/s: 10 s. At 8.5 s, 1.5 s left.
    s.handle(Event::UserSpeechStarted { t: 8.5 }).unwrap();
    assert!(actions(&s.handle(Event::Tick { t: 9.5 }).unwrap()).is_empty());
    s.handle(Event::UserSpeechEnded { t: 9.6 }).unwrap();
    let f = s.handle(Event::AsrFinal { t: 9.8, text: "no what about the water".into() }).unwrap();
    assert_eq!(decisions(&f)[0].0, Strategy::FinishUp);
    assert!(actions(&f).is_empty());

    let mut s = session();
    start(&mut s, 0.0);
    s.handle(Event::UserSpeechStarted { t: 0.5 }).unwrap();
    assert!(actions(&s.handle(Event::Tick { t: 1.5 }).unwrap()).is_empty());
    let f = s.handle(Event::AsrFinal { t: 1.8, text: "no what about the water".into() }).unwrap();
    assert_eq!(decisions(&f)[0].0, Strategy::Ignore);
}

#[test]
fn disruptive_early_wraps_up_late_yields() {
    for (onset, want) in [(4.99, Strategy::AckAndWrapUp), (5.0, Strategy::YieldImmediately)] {
        let mut s = session();
        start(&mut s, 0.0);
        s.handle(Event::UserSpeechStarted { t: onset }).unwrap();
        let f =
            s.handle(Event::AsrFinal { t: onset + 1.0, text: "no i think we should take the water".into() }).unwrap();
        assert_eq!(decisions(&f)[0].0, want, "onset {onset}");
        let a = actions(&f);
        assert_eq!(a[0], "pause_speech");
        assert!(a.contains(&"yield") && a.contains(&"speak"));
    }
}

#[test]
fn times_must_not_go_back_and_must_be_finite() {
    let mut s = session();
    start(&mut s, 5.0);
    assert_eq!(s.handle(Event::Tick { t: 4.0 }), Err(SessionError::TimeWentBack { t: 4.0, last: 5.0 }));
    assert!(matches!(s.handle(Event::Tick { t: f64::NAN }), Err(SessionError::BadTime { .. })));
    assert!(matches!(s.handle(Event::UserSpeechStarted { t: f64::INFINITY }), Err(SessionError::BadTime { .. })));
    // the session goes on as before
    let on = s.handle(Event::UserSpeechStarted { t: 8.0 }).unwrap();
    assert!(matches!(on[..], [Step::Detected { what: Detected::Overlap { said_words: 9, .. }, .. }]));
}

#[test]
fn empty_final_after_pause_resumes() {
    let mut s = session();
    start(&mut s, 0.0);
    s.handle(Event::UserSpeechStarted { t: 4.0 }).unwrap();
    assert_eq!(actions(&s.handle(Event::Tick { t: 4.7 }).unwrap()), ["pause_speech"]);
    let f = s.handle(Event::AsrFinal { t: 5.0, text: "".into() }).unwrap();
    assert_eq!(decisions(&f)[0].0, Strategy::Ignore);
    assert_eq!(actions(&f), ["resume_from"]);
}

#[test]
fn asr_timeout_treats_overlap_as_without_words() {
    let mut s = session();
    start(&mut s, 0.0);
    s.handle(Event::UserSpeechStarted { t: 4.0 }).unwrap();
    s.handle(Event::UserSpeechEnded { t: 4.8 }).unwrap();
    assert!(s.handle(Event::Tick { t: 6.7 }).unwrap().iter().all(|st| !matches!(st, Step::Decided { .. })));
    let t = s.handle(Event::Tick { t: 6.8 }).unwrap();
    assert!(matches!(t[0], Step::Detected { what: Detected::AsrTimeout, .. }));
    assert_eq!(decisions(&t)[0].0, Strategy::Ignore);
    assert_eq!(actions(&t), ["resume_from"]);
    // a late final of that overlap is an ordinary user turn now
    assert!(s.handle(Event::AsrFinal { t: 7.0, text: "hm".into() }).unwrap().is_empty());
}

#[test]
fn word_timings_and_tts_progress() {
    let mut s = session();
    let text = "One two three, four five. Six seven eight nine ten.";
    let times = vec![0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5];
    s.handle(Event::RobotTurnStarted { t: 100.0, text: text.into(), word_times: Some(times), end_s: Some(5.0) })
        .unwrap();
    let on = s.handle(Event::UserSpeechStarted { t: 101.2 }).unwrap();
    match on[0] {
        Step::Detected { what: Detected::Overlap { said_words, remaining_s, .. }, .. } => {
            assert_eq!(said_words, 3);
            assert!((remaining_s - 3.8).abs() < 1e-9, "{remaining_s}");
        }
        ref other => panic!("{other:?}"),
    }
    let mut s = session();
    s.handle(Event::RobotTurnStarted {
        t: 0.0,
        text: text.into(),
        word_times: Some(vec![0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5]),
        end_s: Some(5.0),
    })
    .unwrap();
    // the voice lagged: the host says word 1 is only starting at 1.4 s
    s.handle(Event::TtsProgress { t: 1.4, word: 1 }).unwrap();
    let on = s.handle(Event::UserSpeechStarted { t: 1.5 }).unwrap();
    assert!(matches!(on[0], Step::Detected { what: Detected::Overlap { said_words: 2, .. }, .. }));
    assert!(matches!(s.handle(Event::TtsProgress { t: 1.6, word: 99 }), Err(SessionError::BadProgress { .. })));
    let bad =
        s.handle(Event::RobotTurnStarted { t: 2.0, text: text.into(), word_times: Some(vec![0.0, 1.0]), end_s: None });
    assert!(matches!(bad, Err(SessionError::BadTurn(_))));
    let back =
        s.handle(Event::RobotTurnStarted { t: 2.0, text: "a b".into(), word_times: Some(vec![1.0, 0.5]), end_s: None });
    assert!(matches!(back, Err(SessionError::BadTurn(_))));
}

#[test]
fn second_interruption_counts_from_the_resume_point() {
    let mut s = session();
    start(&mut s, 0.0);
    // clarification at 4.0 s (12 words said) -> repeat, then resume
    s.handle(Event::UserSpeechStarted { t: 4.0 }).unwrap();
    let f = s.handle(Event::AsrFinal { t: 5.0, text: "the parachute?".into() }).unwrap();
    assert_eq!(decisions(&f)[0].0, Strategy::ClarifyAndContinue);
    let (resume, est) = f.iter().fold((None, 0.0), |(r, e), st| match st {
        Step::Action { action: Action::ResumeFrom { word, .. }, .. } => (Some(*word), e),
        Step::Action { action: Action::Speak { est_s, .. }, .. } => (r, *est_s),
        _ => (r, e),
    });
    let resume = resume.expect("resumes");
    // the voice plays word `resume` after the repeat has been said; 1 s later 3 more words
    let t = 5.0 + est + 1.0;
    let on = s.handle(Event::UserSpeechStarted { t }).unwrap();
    match on[0] {
        Step::Detected { what: Detected::Overlap { said_words, .. }, .. } => assert_eq!(said_words, resume + 3),
        ref other => panic!("{other:?}"),
    }
}

#[test]
fn user_speech_while_robot_is_silent_is_a_user_turn() {
    let mut s = session();
    start(&mut s, 0.0);
    s.handle(Event::RobotTurnFinished { t: 10.0 }).unwrap();
    let on = s.handle(Event::UserSpeechStarted { t: 11.0 }).unwrap();
    assert!(matches!(on[..], [Step::Detected { what: Detected::UserTurn, .. }]));
    assert!(s.handle(Event::AsrFinal { t: 12.0, text: "what next".into() }).unwrap().is_empty());
    assert_eq!(s.history().len(), 2);
    assert_eq!(s.history()[0].text, TEXT);
}

#[test]
fn events_round_trip_as_json() {
    let ev: Event = serde_json::from_str(r#"{"event":"asr_partial","t":1.5,"text":"luna"}"#).unwrap();
    assert_eq!(ev, Event::AsrPartial { t: 1.5, text: "luna".into() });
    assert!(serde_json::from_str::<Event>(r#"{"event":"asr_partial","t":1.5}"#).is_err());
    assert!(serde_json::from_str::<Event>(r#"{"event":"dance","t":1.5}"#).is_err());
    let json = serde_json::to_value(Step::Action { t: 2.0, action: Action::ResumeFrom { word: 3, text: "x".into() } })
        .unwrap();
    assert_eq!(json, serde_json::json!({"type": "action", "t": 2.0, "action": "resume_from", "word": 3, "text": "x"}));
}
