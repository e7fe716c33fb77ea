//! Goals from operators, on `dmpc/{fleet}/agent/{id}/goal`: `{x, y}`, `{x, y, theta}`,
//! `{waypoints: [[x, y], ...]}` or `{cancel: true}`, as a `put` (fire and forget) or a `get` with the
//! same payload (answered `{ok: true, ...}` or an error reply that says why). Parsing is strict
//! and every rejection names its reason; nothing here touches the controller.

use crate::scenario::Arena;
use serde::{Deserialize, Serialize};

/// Larger payloads are refused unread.
pub const MAX_GOAL_BYTES: usize = 64 * 1024;
/// Longest accepted route.
pub const MAX_WAYPOINTS: usize = 1000;

/// A validated request.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum GoalRequest {
    /// Go to these waypoints in order (a single goal is a route of one); with a `heading`
    /// (`{x, y, theta}`), turn to face it at the last one.
    Route {
        waypoints: Vec<[f64; 2]>,
        heading: Option<f64>,
    },
    /// Stop and hold where you are.
    Cancel,
}

/// Why a goal was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GoalError {
    #[error("payload of {0} bytes is larger than the limit of {MAX_GOAL_BYTES}")]
    TooLarge(usize),
    #[error("malformed JSON: {0}")]
    Malformed(String),
    #[error("{0} is not a finite number")]
    NotFinite(String),
    #[error("({x}, {y}) is outside the arena {min:?}..{max:?}")]
    OutsideArena {
        x: f64,
        y: f64,
        min: [f64; 2],
        max: [f64; 2],
    },
    #[error("empty route: give at least one waypoint")]
    EmptyRoute,
    #[error("route of {0} waypoints is longer than {MAX_WAYPOINTS}")]
    RouteTooLong(usize),
    #[error(
        "need {{x, y}}, {{x, y, theta}}, {{waypoints: [[x, y], ...]}} or {{cancel: true}}: {0}"
    )]
    Shape(String),
    #[error(
        "a goal or route is for one robot: put it on {own}, not on {key}, which names several \
         (only {{\"cancel\": true}} may go to several robots at once)"
    )]
    ForSeveral { key: String, own: String },
}

/// Whether a key expression has wildcard chunks (`*`, `**`, `$*`), so that it may name several
/// keys: a put or get on it reaches every robot whose key it matches.
pub fn names_several(key: &str) -> bool {
    key.split('/').any(|chunk| chunk.contains('*'))
}

/// [`parse_goal`] for a payload that came on the key expression `key` to the robot whose goal
/// key is `own`. A key with wildcards reached every robot it matches, each with the same
/// payload: a cancel is a fleet-wide stop and is taken, but a goal or route would send them all
/// to the same points, which no two can reach, so it is refused by each.
pub fn parse_goal_on(
    key: &str,
    own: &str,
    bytes: &[u8],
    arena: &Arena,
    margin: f64,
) -> Result<GoalRequest, GoalError> {
    match parse_goal(bytes, arena, margin)? {
        GoalRequest::Route { .. } if key != own => Err(GoalError::ForSeveral {
            key: key.into(),
            own: own.into(),
        }),
        g => Ok(g),
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawGoal {
    x: Option<f64>,
    y: Option<f64>,
    theta: Option<f64>,
    waypoints: Option<Vec<Vec<f64>>>,
    cancel: Option<bool>,
}

/// Parses and validates a goal payload against the arena (shrunk by `margin`, the robot radius).
///
/// Long, on purpose: one branch per shape an operator may send, each with the message that says
/// what was wrong with it.
pub fn parse_goal(bytes: &[u8], arena: &Arena, margin: f64) -> Result<GoalRequest, GoalError> {
    if bytes.len() > MAX_GOAL_BYTES {
        return Err(GoalError::TooLarge(bytes.len()));
    }
    let text = std::str::from_utf8(bytes).map_err(|e| GoalError::Malformed(e.to_string()))?;
    // Python's json.dumps writes NaN and Infinity, which JSON does not have: name them.
    for token in ["NaN", "Infinity"] {
        if text.contains(token) {
            return Err(GoalError::NotFinite(token.into()));
        }
    }
    let raw: RawGoal = serde_json::from_str(text).map_err(|e| {
        if e.is_data() {
            GoalError::Shape(e.to_string())
        } else {
            GoalError::Malformed(e.to_string())
        }
    })?;
    let check = |x: f64, y: f64, what: &str| -> Result<[f64; 2], GoalError> {
        if !x.is_finite() || !y.is_finite() {
            return Err(GoalError::NotFinite(what.into()));
        }
        let (lo, hi) = (
            [arena.min[0] + margin, arena.min[1] + margin],
            [arena.max[0] - margin, arena.max[1] - margin],
        );
        if x < lo[0] || x > hi[0] || y < lo[1] || y > hi[1] {
            return Err(GoalError::OutsideArena {
                x,
                y,
                min: lo,
                max: hi,
            });
        }
        Ok([x, y])
    };
    match raw {
        RawGoal {
            cancel: Some(true),
            x: None,
            y: None,
            theta: None,
            waypoints: None,
        } => Ok(GoalRequest::Cancel),
        RawGoal {
            x: Some(x),
            y: Some(y),
            waypoints: None,
            cancel: None,
            theta,
        } => {
            if theta.is_some_and(|t| !t.is_finite()) {
                return Err(GoalError::NotFinite("theta".into()));
            }
            Ok(GoalRequest::Route {
                waypoints: vec![check(x, y, "x/y")?],
                heading: theta.map(crate::model::wrap_angle),
            })
        }
        RawGoal {
            waypoints: Some(w),
            x: None,
            y: None,
            theta: None,
            cancel: None,
        } => {
            if w.is_empty() {
                return Err(GoalError::EmptyRoute);
            }
            if w.len() > MAX_WAYPOINTS {
                return Err(GoalError::RouteTooLong(w.len()));
            }
            w.iter()
                .enumerate()
                .map(|(k, p)| match p.as_slice() {
                    [x, y] => check(*x, *y, &format!("waypoints[{k}]")),
                    _ => Err(GoalError::Shape(format!("waypoints[{k}] must be [x, y]"))),
                })
                .collect::<Result<Vec<_>, _>>()
                .map(|waypoints| GoalRequest::Route {
                    waypoints,
                    heading: None,
                })
        }
        _ => Err(GoalError::Shape("fields do not form one of these".into())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const A: Arena = Arena {
        min: [-2.0, -2.0],
        max: [2.0, 2.0],
    };

    fn p(s: &str) -> Result<GoalRequest, GoalError> {
        parse_goal(s.as_bytes(), &A, 0.1)
    }

    /// A goal put on a key with wildcards reaches several robots: each refuses it, naming its own
    /// key; a cancel is taken by each (a fleet-wide stop); the robot's own key takes both.
    #[test]
    fn a_goal_for_several_robots_is_refused_and_a_cancel_for_several_is_taken() {
        let own = "dmpc/demo/agent/3/goal";
        let on = |key: &str, body: &str| parse_goal_on(key, own, body.as_bytes(), &A, 0.1);
        for key in [
            "dmpc/demo/agent/*/goal",
            "dmpc/demo/**",
            "dmpc/demo/agent/$*3/goal",
        ] {
            assert!(names_several(key), "{key}");
            let e = on(key, r#"{"x": 1, "y": 1}"#).unwrap_err();
            assert_eq!(
                e,
                GoalError::ForSeveral {
                    key: key.into(),
                    own: own.into()
                }
            );
            let text = e.to_string();
            assert!(text.contains(own) && text.contains(key), "{text}");
            assert_eq!(on(key, r#"{"cancel": true}"#), Ok(GoalRequest::Cancel));
            // Bad input is still said as such, wherever it came.
            assert!(matches!(on(key, "{"), Err(GoalError::Malformed(_))));
        }
        assert!(!names_several(own));
        assert!(on(own, r#"{"waypoints": [[1, 1], [0, 0]]}"#).is_ok());
        assert_eq!(on(own, r#"{"cancel": true}"#), Ok(GoalRequest::Cancel));
    }

    #[test]
    fn accepts_the_three_forms_and_cancel() {
        let route = |waypoints: Vec<[f64; 2]>, heading| GoalRequest::Route { waypoints, heading };
        assert_eq!(
            p(r#"{"x": 1, "y": -1}"#),
            Ok(route(vec![[1.0, -1.0]], None))
        );
        assert_eq!(
            p(r#"{"x": 1, "y": -1, "theta": 0.5}"#),
            Ok(route(vec![[1.0, -1.0]], Some(0.5)))
        );
        // Headings are wrapped into (-pi, pi].
        let Ok(GoalRequest::Route {
            heading: Some(h), ..
        }) = p(r#"{"x": 1, "y": -1, "theta": 7}"#)
        else {
            panic!("theta = 7 rejected")
        };
        assert!((h - (7.0 - std::f64::consts::TAU)).abs() < 1e-12);
        assert_eq!(
            p(r#"{"waypoints": [[0, 0], [1, 1]]}"#),
            Ok(route(vec![[0.0, 0.0], [1.0, 1.0]], None))
        );
        assert_eq!(p(r#"{"cancel": true}"#), Ok(GoalRequest::Cancel));
    }

    #[test]
    fn rejects_bad_input_with_reasons() {
        assert!(matches!(p("{x: 1"), Err(GoalError::Malformed(_))));
        assert!(matches!(
            p(r#"{"x": NaN, "y": 0}"#),
            Err(GoalError::NotFinite(_))
        ));
        assert!(matches!(
            p(r#"{"x": 5, "y": 0}"#),
            Err(GoalError::OutsideArena { .. })
        ));
        assert_eq!(p(r#"{"waypoints": []}"#), Err(GoalError::EmptyRoute));
        assert!(matches!(p(r#"{"x": 1}"#), Err(GoalError::Shape(_))));
        assert!(matches!(
            p(r#"{"x": 1, "y": 1, "waypoints": [[0, 0]]}"#),
            Err(GoalError::Shape(_))
        ));
        assert!(matches!(
            p(r#"{"waypoints": [[0, 0, 0]]}"#),
            Err(GoalError::Shape(_))
        ));
        assert!(matches!(p(r#"{"speed": 3}"#), Err(GoalError::Shape(_))));
        let big = vec![b' '; MAX_GOAL_BYTES + 1];
        assert_eq!(
            parse_goal(&big, &A, 0.1),
            Err(GoalError::TooLarge(MAX_GOAL_BYTES + 1))
        );
    }

    mod hostile {
        use super::*;
        use proptest::prelude::*;

        /// Every accepted route is finite, inside the arena shrunk by the margin, and bounded.
        fn assert_sane(r: &Result<GoalRequest, GoalError>) {
            if let Ok(GoalRequest::Route { waypoints, heading }) = r {
                assert!(!waypoints.is_empty() && waypoints.len() <= MAX_WAYPOINTS);
                for w in waypoints {
                    assert!(w.iter().all(|v| v.is_finite()), "{w:?}");
                    assert!(w[0] >= A.min[0] + 0.1 - 1e-12 && w[0] <= A.max[0] - 0.1 + 1e-12);
                    assert!(w[1] >= A.min[1] + 0.1 - 1e-12 && w[1] <= A.max[1] - 0.1 + 1e-12);
                }
                if let Some(h) = heading {
                    assert!(h.is_finite() && h.abs() <= std::f64::consts::PI + 1e-12);
                }
            }
        }

        /// Any number, including the ones JSON cannot carry as numbers (written as strings or
        /// Python's `NaN`/`Infinity`, or huge).
        fn number() -> impl Strategy<Value = String> {
            prop_oneof![
                any::<f64>().prop_map(|v| format!("{v:?}")),
                (-3.0f64..3.0).prop_map(|v| v.to_string()),
                Just("NaN".to_string()),
                Just("-Infinity".to_string()),
                Just("1e999".to_string()),
                Just("\"1\"".to_string()),
                Just("null".to_string()),
                Just("[1]".to_string()),
            ]
        }

        proptest! {
            #[test]
            fn arbitrary_bytes_never_panic_and_what_passes_is_sane(
                bytes in proptest::collection::vec(any::<u8>(), 0..512),
            ) {
                assert_sane(&parse_goal(&bytes, &A, 0.1));
            }

            #[test]
            fn hostile_well_formed_goals_never_panic_and_what_passes_is_sane(
                x in number(),
                y in number(),
                theta in proptest::option::of(number()),
                route in proptest::collection::vec((number(), number()), 0..8),
                shape in 0..4u8,
            ) {
                let text = match shape {
                    0 => format!("{{\"x\": {x}, \"y\": {y}}}"),
                    1 => format!(
                        "{{\"x\": {x}, \"y\": {y}, \"theta\": {}}}",
                        theta.unwrap_or_else(|| "0".into())
                    ),
                    2 => {
                        let pts: Vec<String> =
                            route.iter().map(|(a, b)| format!("[{a}, {b}]")).collect();
                        format!("{{\"waypoints\": [{}]}}", pts.join(", "))
                    }
                    _ => format!("{{\"cancel\": {x}, \"x\": {y}}}"),
                };
                assert_sane(&parse_goal(text.as_bytes(), &A, 0.1));
            }
        }
    }
}
