//! # bargein
//!
//! Interruption handling for conversational robots and voice agents, after Cao et al.,
//! "Interruption Handling for Conversational Robots". While the robot speaks, `bargein` detects
//! overlapping user speech, classifies the interrupter's intent (cooperative agreement,
//! assistance, clarification, or disruptive) and picks a handling strategy.
//!
//! The modules follow the data path:
//! [`detect`] → [`features`] → [`classify`] → [`policy`] → [`respond`], with [`session`] driving
//! them in real time. [`pipeline`] makes one offline decision through the same stages; [`data`]
//! reads and writes case files and [`eval`] scores classifiers on them. [`serve`] puts a session
//! behind a JSON Lines protocol for hosts in other languages (`bargein serve`), and [`export`]
//! writes the student as an ONNX graph for other runtimes.
//!
//! One decision, offline:
//!
//! ```
//! use bargein::{classify::RulesClassifier, pipeline::{Decider, Query}, Intent, Strategy};
//!
//! let decider = Decider::new(Box::new(RulesClassifier));
//! let robot = "We need the parachute. It gives twelve square metres of shade, and it can be a signal.";
//! // the user cuts in 2.4 s into the turn, after about 7 words, with an echo question
//! let decision = decider.decide(&Query::new(robot, 2.4, "twelve?")).unwrap();
//! assert_eq!(decision.intent(), Some(Intent::Clarification));
//! assert_eq!(decision.strategy, Strategy::ClarifyAndContinue);
//! ```
//!
//! In real time, a [`session::Session`] takes the host's events and returns actions:
//!
//! ```
//! use bargein::classify::RulesClassifier;
//! use bargein::session::{Action, Event, Session, SessionConfig, Step};
//!
//! let mut s = Session::new(SessionConfig::default(), Box::new(RulesClassifier));
//! let text = "Great! The flashlight is on our list. Next, I suggest a parachute. It can be a shelter.";
//! s.handle(Event::RobotTurnStarted { t: 0.0, text: text.into(), word_times: None, end_s: None }).unwrap();
//! s.handle(Event::UserSpeechStarted { t: 3.6 }).unwrap();
//! s.handle(Event::AsrPartial { t: 3.8, text: "luna".into() }).unwrap();
//! let steps = s.handle(Event::AsrPartial { t: 4.0, text: "luna wait".into() });
//! // nothing more to decide: the wakeword made the robot yield at the first partial
//! assert!(steps.unwrap().is_empty());
//! let steps = s.handle(Event::AsrFinal { t: 4.4, text: "luna wait what about water".into() }).unwrap();
//! let actions: Vec<&Action> = steps.iter().filter_map(|st| match st { Step::Action { action, .. } => Some(action), _ => None }).collect();
//! assert!(matches!(actions[..], [Action::Speak { .. }]), "the new response after yielding");
//! ```

pub mod classify;
pub mod data;
pub mod detect;
pub mod eval;
pub mod export;
pub mod features;
pub mod llm;
pub mod pipeline;
pub mod policy;
pub mod render;
pub mod respond;
pub mod serve;
pub mod session;
pub mod train;

pub use classify::Intent;
pub use policy::Strategy;

/// The README's Rust examples, run as doc tests.
#[cfg(doctest)]
#[doc = include_str!("../README.md")]
pub struct ReadmeDoctests;
