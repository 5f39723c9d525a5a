//! Golden test from the paper's Table 3 (Cao et al.): for each row — coded type, type given by
//! the model, handling, count — the policy picks the paper's handling from the model's type and
//! the timing, and with the successful-handling table of DESIGN §2 the 111 interruptions give
//! exactly ignore 30/111 = 27.03%, always yield 94/111 = 84.68%, intent-based 105/111 = 94.59%.

use bargein::classify::{Classifier, ClassifyError, Input, Intent, Probs};
use bargein::data::Case;
use bargein::eval::evaluate;
use bargein::pipeline::{Decider, Query};
use bargein::Strategy;

/// Returns the intent written in the case's `context`: the "type (by model)" column.
struct ModelColumn;

impl Classifier for ModelColumn {
    fn name(&self) -> &str {
        "table3"
    }
    fn classify(&self, input: &Input<'_>) -> Result<Probs, ClassifyError> {
        let intent: Intent = input.context.parse().map_err(|e: bargein::classify::UnknownIntent| {
            ClassifyError::Failed { name: "table3".into(), reason: e.to_string() }
        })?;
        Ok(Probs::certain(intent))
    }
}

const ROBOT: &str = "Great! The flashlight is now on our list. Next, I suggest the parachute. It can be used as a \
     shelter and for signaling, and it weighs very little, so carrying it across the sand is easy. \
     After that we should talk about the mirror and the water.";

#[derive(Clone)]
struct Row {
    coded: Intent,
    model: Option<Intent>, // None: N/A (a rule decided)
    handling: Strategy,
    n: usize,
    user_text: &'static str,
    elapsed_s: f64,
    remaining_s: f64,
}

fn rows() -> Vec<Row> {
    use Intent::*;
    use Strategy::*;
    let r = |coded, model, handling, n, user_text, elapsed_s, remaining_s| Row {
        coded,
        model,
        handling,
        n,
        user_text,
        elapsed_s,
        remaining_s,
    };
    vec![
        // < 2 s of planned speech: finish-up (2 agreements, 1 assistance, 1 clarification, 9 disruptive)
        r(Agreement, None, FinishUp, 2, "yeah okay", 8.0, 1.5),
        r(Assistance, None, FinishUp, 1, "the compass", 8.0, 1.2),
        r(Clarification, None, FinishUp, 1, "what percent", 8.0, 1.9),
        r(Disruptive, None, FinishUp, 9, "what about the pistol then", 8.0, 0.8),
        // agreement
        r(Agreement, Some(Agreement), Continue, 12, "yeah", 6.0, 6.0),
        r(Agreement, Some(Agreement), AckAndContinue, 2, "that's a good idea", 6.0, 6.0),
        r(Agreement, Some(Disruptive), YieldImmediately, 2, "oh go ahead and keep going", 7.0, 5.0),
        // assistance
        r(Assistance, Some(Assistance), AckAndContinue, 1, "another thing I was thinking was jack knife", 6.0, 6.0),
        // clarification
        r(
            Clarification,
            Some(Clarification),
            ClarifyAndContinue,
            7,
            "uh do we need the raincoat and the parachute",
            6.0,
            6.0,
        ),
        r(Clarification, Some(Disruptive), YieldImmediately, 1, "what percent", 6.0, 6.0),
        // disruptive, wakeword not used
        r(Disruptive, Some(Disruptive), YieldImmediately, 17, "how many states have capital punishment", 6.0, 6.0),
        r(Disruptive, Some(Disruptive), AckAndWrapUp, 5, "I do not think the cosmetic mirror is necessary", 3.0, 9.0),
        r(Disruptive, Some(Agreement), AckAndContinue, 1, "okay okay okay", 6.0, 6.0),
        r(Disruptive, Some(Assistance), AckAndContinue, 1, "the first aid kit", 6.0, 6.0),
        r(Disruptive, Some(Clarification), ClarifyAndContinue, 3, "is the pistol better than the knife", 6.0, 6.0),
        // the robot's LLM failed to format its answer and it fell back to its default handling;
        // the policy's choice for the model's type is clarify-and-continue
        r(Disruptive, Some(Clarification), ClarifyAndContinue, 1, "why not the vodka", 6.0, 6.0),
        // disruptive, wakeword used
        r(
            Disruptive,
            None,
            YieldImmediately,
            43,
            "Luna, what do you think about adding the pistol to the list?",
            6.0,
            6.0,
        ),
        // wakeword not heard by the ASR: the model took it for a backchannel
        r(Disruptive, Some(Agreement), Continue, 2, "una wait", 6.0, 6.0),
    ]
}

fn cases() -> Vec<(Row, Case)> {
    let mut out = Vec::new();
    for (ri, row) in rows().into_iter().enumerate() {
        for k in 0..row.n {
            let mut c = Case::new(format!("t3-{ri}-{k}"), ROBOT, row.elapsed_s, row.user_text);
            c.remaining_s = Some(row.remaining_s);
            c.label = Some(row.coded);
            // rows decided by a rule carry the coded type; ModelColumn is not asked for them
            c.context = row.model.unwrap_or(row.coded).as_str().to_string();
            out.push((row.clone(), c));
        }
    }
    out
}

#[test]
fn policy_picks_the_papers_handling_for_every_row() {
    let decider = Decider::new(Box::new(ModelColumn));
    let cases = cases();
    assert_eq!(cases.len(), 111);
    for (row, case) in &cases {
        let d = decider.decide(&Query::from_case(case)).unwrap();
        assert_eq!(d.strategy, row.handling, "row {:?}/{:?} {:?}", row.coded, row.model, row.user_text);
        match row.model {
            None => assert_eq!(d.decided_by, bargein::pipeline::DecidedBy::Rule),
            Some(m) => assert_eq!(d.intent(), Some(m)),
        }
    }
}

#[test]
fn successful_handling_matches_the_paper() {
    let decider = Decider::new(Box::new(ModelColumn));
    let cases: Vec<Case> = cases().into_iter().map(|(_, c)| c).collect();
    let report = evaluate(&decider, &cases).unwrap();
    assert_eq!(report.n, 111);
    let ps = &report.policy_success;
    assert_eq!((ps["ignore"] * 111.0).round() as usize, 30);
    assert_eq!((ps["always_yield"] * 111.0).round() as usize, 94);
    assert_eq!((ps["model"] * 111.0).round() as usize, 105);
    assert_eq!(format!("{:.2}", ps["ignore"] * 100.0), "27.03");
    assert_eq!(format!("{:.2}", ps["always_yield"] * 100.0), "84.68");
    assert_eq!(format!("{:.2}", ps["model"] * 100.0), "94.59");
}
