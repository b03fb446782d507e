//! The node's declared parameters, as rclcpp keeps them: every setting of `stepp node` is
//! one (named like its flag, `-` as `_`), with a type, a description and whether it can
//! change while the node runs. The live ones (threshold, overlay, status period, adaptation
//! on/off) are shared with the running node through `LiveSettings` and take effect from
//! the next frame; setting any other is refused with the reason, as a read-only
//! parameter is in rclcpp.
//!
//! Where a value comes from: a command-line flag beats `-p name:=value`, which beats the
//! params files (`--params-file`, repeatable, matched to the node as rcl matches them:
//! full name, bare name, `/**`, `/**/name`; among files, rcl's order: node entries in the
//! order they first appear, later values replacing earlier ones).

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};

use crate::error::{Error, Result};

/// `rcl_interfaces/msg/ParameterValue`.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    NotSet,
    Bool(bool),
    Integer(i64),
    Double(f64),
    String(String),
    ByteArray(Vec<u8>),
    BoolArray(Vec<bool>),
    IntegerArray(Vec<i64>),
    DoubleArray(Vec<f64>),
    StringArray(Vec<String>),
}

/// `rcl_interfaces/msg/ParameterType` constants, in order.
pub const TYPE_NAMES: [&str; 10] = [
    "not set",
    "bool",
    "integer",
    "double",
    "string",
    "byte array",
    "bool array",
    "integer array",
    "double array",
    "string array",
];

impl Value {
    /// The `ParameterType` constant.
    pub fn type_id(&self) -> u8 {
        match self {
            Value::NotSet => 0,
            Value::Bool(_) => 1,
            Value::Integer(_) => 2,
            Value::Double(_) => 3,
            Value::String(_) => 4,
            Value::ByteArray(_) => 5,
            Value::BoolArray(_) => 6,
            Value::IntegerArray(_) => 7,
            Value::DoubleArray(_) => 8,
            Value::StringArray(_) => 9,
        }
    }

    pub fn as_bool(&self) -> Option<bool> {
        match self {
            Value::Bool(b) => Some(*b),
            _ => None,
        }
    }
    pub fn as_integer(&self) -> Option<i64> {
        match self {
            Value::Integer(i) => Some(*i),
            _ => None,
        }
    }
    /// A double, or an integer read as one (a YAML `1` for a double parameter).
    pub fn as_double(&self) -> Option<f64> {
        match self {
            Value::Double(d) => Some(*d),
            Value::Integer(i) => Some(*i as f64),
            _ => None,
        }
    }
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::String(s) => Some(s),
            _ => None,
        }
    }

    /// The value as its flag takes it on the command line (None: not set). A list of
    /// numbers, for a flag that takes several ("fx fy cx cy width height"), joins with
    /// spaces.
    pub fn as_flag_text(&self) -> Option<String> {
        let join = |v: Vec<String>| v.join(" ");
        Some(match self {
            Value::NotSet => return None,
            Value::Bool(b) => b.to_string(),
            Value::Integer(i) => i.to_string(),
            Value::Double(d) => d.to_string(),
            Value::String(s) => s.clone(),
            Value::ByteArray(v) => join(v.iter().map(|x| x.to_string()).collect()),
            Value::BoolArray(v) => join(v.iter().map(|x| x.to_string()).collect()),
            Value::IntegerArray(v) => join(v.iter().map(|x| x.to_string()).collect()),
            Value::DoubleArray(v) => join(v.iter().map(|x| x.to_string()).collect()),
            Value::StringArray(v) => v.join(","),
        })
    }

    /// As `ros2 param get` words it.
    pub fn describe(&self) -> String {
        match self {
            Value::NotSet => "not set".into(),
            Value::String(s) => format!("'{s}'"),
            v => v.as_flag_text().unwrap_or_default(),
        }
    }

    /// This value converted to `ty` where rclcpp would take it for a parameter of that
    /// type (an integer for a double; a list of numbers, or one number, for a string a
    /// flag reads as numbers); None when it would be refused.
    pub fn coerce(&self, ty: u8) -> Option<Value> {
        if self.type_id() == ty {
            return Some(self.clone());
        }
        match (ty, self) {
            (3, Value::Integer(i)) => Some(Value::Double(*i as f64)),
            (4, Value::IntegerArray(_) | Value::DoubleArray(_) | Value::StringArray(_)) => {
                self.as_flag_text().map(Value::String)
            }
            (4, Value::Integer(_) | Value::Double(_)) => self.as_flag_text().map(Value::String),
            // a list parameter given one value: a list of one (one camera)
            (9, Value::String(s)) => Some(Value::StringArray(vec![s.clone()])),
            (7, Value::Integer(i)) => Some(Value::IntegerArray(vec![*i])),
            _ => None,
        }
    }
}

/// `rcl_interfaces/msg/ParameterDescriptor`.
#[derive(Clone, Debug, PartialEq)]
pub struct Descriptor {
    pub name: String,
    pub ty: u8,
    pub description: String,
    pub additional_constraints: String,
    pub read_only: bool,
    /// `FloatingPointRange` (from, to, step).
    pub float_range: Option<(f64, f64, f64)>,
    /// `IntegerRange` (from, to, step).
    pub integer_range: Option<(i64, i64, u64)>,
}

/// One declared parameter: how it is described, and its value now.
#[derive(Clone, Debug, PartialEq)]
pub struct Declared {
    pub descriptor: Descriptor,
    pub value: Value,
}

/// The settings the running node reads at every frame (and every status line): what a
/// parameter set changes.
#[derive(Debug)]
pub struct LiveSettings {
    threshold: AtomicU32,
    overlay: AtomicBool,
    status_ms: AtomicU64,
    adapt: AtomicBool,
}

impl LiveSettings {
    pub fn new(threshold: f32, overlay: bool, status_s: f64, adapt: bool) -> LiveSettings {
        LiveSettings {
            threshold: AtomicU32::new(threshold.to_bits()),
            overlay: AtomicBool::new(overlay),
            status_ms: AtomicU64::new((status_s * 1e3).round().max(1.0) as u64),
            adapt: AtomicBool::new(adapt),
        }
    }
    /// The traversability threshold the overlay is drawn at.
    pub fn threshold(&self) -> f32 {
        f32::from_bits(self.threshold.load(Ordering::Relaxed))
    }
    pub fn overlay(&self) -> bool {
        self.overlay.load(Ordering::Relaxed)
    }
    pub fn status_every(&self) -> std::time::Duration {
        std::time::Duration::from_millis(self.status_ms.load(Ordering::Relaxed))
    }
    /// Whether the adaptation learns from new frames (and installs new models).
    pub fn adapt(&self) -> bool {
        self.adapt.load(Ordering::Relaxed)
    }
}

/// The parameters that change live, and what they set.
pub const LIVE: [&str; 4] = ["threshold", "overlay", "status_s", "adapt"];

/// Why a parameter that is not live is read-only (its descriptor says it, and a set is
/// refused with it).
pub const READ_ONLY_WHY: &str = "read-only while the node runs: it shapes what the node \
     was built with (model, engine, topics, queues); restart the node with the new value";

/// The node's parameters: declared once at the start, read and set over the
/// rcl_interfaces services.
pub struct Parameters {
    params: BTreeMap<String, Declared>,
    pub live: std::sync::Arc<LiveSettings>,
    /// Whether the node was started adapting (`adapt` can be switched only then).
    adapting: bool,
}

impl Parameters {
    /// `declared`: every parameter with its descriptor and value (the live ones' values
    /// are taken from `live` as they are).
    pub fn new(
        declared: Vec<Declared>,
        live: std::sync::Arc<LiveSettings>,
        adapting: bool,
    ) -> Parameters {
        let params = declared
            .into_iter()
            .map(|mut d| {
                d.descriptor.read_only = !LIVE.contains(&d.descriptor.name.as_str());
                if d.descriptor.read_only && d.descriptor.additional_constraints.is_empty() {
                    d.descriptor.additional_constraints = READ_ONLY_WHY.into();
                }
                (d.descriptor.name.clone(), d)
            })
            .collect();
        Parameters {
            params,
            live,
            adapting,
        }
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.params.keys().map(String::as_str)
    }

    pub fn get(&self, name: &str) -> Option<&Declared> {
        self.params.get(name)
    }

    pub fn all(&self) -> impl Iterator<Item = &Declared> {
        self.params.values()
    }

    /// `ros2 param list`: names under `prefixes` (all when empty) at most `depth` dots
    /// below them (0: any depth), and the prefixes of the names left out by depth.
    pub fn list(&self, prefixes: &[String], depth: u64) -> (Vec<String>, Vec<String>) {
        let mut names = vec![];
        let mut deeper = std::collections::BTreeSet::new();
        for name in self.params.keys() {
            let under = if prefixes.is_empty() {
                Some("")
            } else {
                prefixes
                    .iter()
                    .find(|p| name == *p || name.starts_with(&format!("{p}.")))
                    .map(|p| p.as_str())
            };
            let Some(prefix) = under else {
                continue;
            };
            let rest = name[prefix.len()..].trim_start_matches('.');
            let dots = rest.matches('.').count() as u64;
            if depth == 0 || dots < depth {
                names.push(name.clone());
            } else if let Some((p, _)) = name.rsplit_once('.') {
                deeper.insert(p.to_string());
            }
        }
        (names, deeper.into_iter().collect())
    }

    /// Check a set without applying it: Ok(the value as stored), or the reason it is
    /// refused (rclcpp's words where it has them).
    pub fn check(&self, name: &str, value: &Value) -> std::result::Result<Value, String> {
        let Some(d) = self.params.get(name) else {
            return Err(format!(
                "parameter '{name}' cannot be set because it was not declared (stepp node \
                 declares: {})",
                self.params.keys().cloned().collect::<Vec<_>>().join(", ")
            ));
        };
        if d.descriptor.read_only {
            return Err(format!("parameter '{name}' is {READ_ONLY_WHY}"));
        }
        let ty = d.descriptor.ty;
        let Some(v) = value.coerce(ty) else {
            return Err(format!(
                "Wrong parameter type, parameter {{{name}}} is of type {{{}}}, setting it to \
                 {{{}}} is not allowed.",
                TYPE_NAMES[ty as usize],
                TYPE_NAMES.get(value.type_id() as usize).unwrap_or(&"?")
            ));
        };
        match name {
            "threshold" => {
                let t = v.as_double().unwrap_or(f64::NAN);
                if !(t.is_finite() && (0.0..=1.0).contains(&t)) {
                    return Err(format!("threshold {t} must be a cost in [0, 1]"));
                }
            }
            "status_s" => {
                let s = v.as_double().unwrap_or(f64::NAN);
                if !(s.is_finite() && s > 0.0 && s <= 86_400.0) {
                    return Err(format!("status_s {s} must be seconds > 0 (up to a day)"));
                }
            }
            "adapt" if !self.adapting && v.as_bool() == Some(true) => {
                return Err("adapt cannot be switched on: the node was started without \
                            --adapt (no adaptation to resume; restart it with --adapt)"
                    .into());
            }
            _ => {}
        }
        Ok(v)
    }

    /// Set a live parameter (checked first): the running node sees it from its next frame.
    pub fn set(&mut self, name: &str, value: &Value) -> std::result::Result<Value, String> {
        let v = self.check(name, value)?;
        let live = &self.live;
        match name {
            "threshold" => live.threshold.store(
                (v.as_double().unwrap_or(0.0) as f32).to_bits(),
                Ordering::Relaxed,
            ),
            "overlay" => live
                .overlay
                .store(v.as_bool() == Some(true), Ordering::Relaxed),
            "status_s" => live.status_ms.store(
                (v.as_double().unwrap_or(1.0) * 1e3).round().max(1.0) as u64,
                Ordering::Relaxed,
            ),
            "adapt" => live
                .adapt
                .store(v.as_bool() == Some(true), Ordering::Relaxed),
            _ => unreachable!("check() lets only the live parameters through"),
        }
        self.params.get_mut(name).unwrap().value = v.clone();
        Ok(v)
    }
}

/// Refuse values for parameters stepp does not declare (a typo must not be silently
/// ignored): names the unknown ones and where they came from.
pub fn unknown(values: &BTreeMap<String, (Value, String)>, declared: &[&str]) -> Result<()> {
    let bad: Vec<String> = values
        .iter()
        .filter(|(k, _)| !declared.contains(&k.as_str()))
        .map(|(k, (_, from))| format!("'{k}' (from {from})"))
        .collect();
    if bad.is_empty() {
        return Ok(());
    }
    Err(Error::Config(format!(
        "stepp node has no parameter {}; its parameters are: {}",
        bad.join(", "),
        declared.join(", ")
    )))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decl(name: &str, v: Value) -> Declared {
        Declared {
            descriptor: Descriptor {
                name: name.into(),
                ty: v.type_id(),
                description: String::new(),
                additional_constraints: String::new(),
                read_only: false,
                float_range: None,
                integer_range: None,
            },
            value: v,
        }
    }

    #[test]
    fn live_parameters_set_and_others_are_refused_with_the_reason() {
        let live = std::sync::Arc::new(LiveSettings::new(0.35, false, 5.0, false));
        let mut p = Parameters::new(
            vec![
                decl("threshold", Value::Double(0.35)),
                decl("overlay", Value::Bool(false)),
                decl("status_s", Value::Double(5.0)),
                decl("adapt", Value::Bool(false)),
                decl("size", Value::Integer(448)),
                decl("cloud.voxel", Value::Double(0.1)),
            ],
            live.clone(),
            false,
        );
        assert_eq!(
            p.set("threshold", &Value::Integer(1)),
            Ok(Value::Double(1.0))
        );
        assert_eq!(live.threshold(), 1.0);
        p.set("overlay", &Value::Bool(true)).unwrap();
        assert!(live.overlay());
        p.set("status_s", &Value::Double(0.5)).unwrap();
        assert_eq!(live.status_every().as_millis(), 500);
        let e = p.set("size", &Value::Integer(224)).unwrap_err();
        assert!(e.contains("read-only") && e.contains("restart"), "{e}");
        assert!(p.get("size").unwrap().descriptor.read_only);
        assert!(p.set("threshold", &Value::Double(2.0)).is_err());
        assert!(
            p.set("overlay", &Value::String("x".into()))
                .unwrap_err()
                .contains("type")
        );
        assert!(
            p.set("nope", &Value::Bool(true))
                .unwrap_err()
                .contains("not declared")
        );
        assert!(
            p.set("adapt", &Value::Bool(true))
                .unwrap_err()
                .contains("--adapt")
        );
        let (names, deeper) = p.list(&[], 1);
        assert!(names.contains(&"size".to_string()) && !names.contains(&"cloud.voxel".into()));
        assert_eq!(deeper, vec!["cloud".to_string()]);
        assert_eq!(
            p.list(&["cloud".into()], 0).0,
            vec!["cloud.voxel".to_string()]
        );
    }
}
