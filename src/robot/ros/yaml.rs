//! ROS 2 parameter YAML as rcl_yaml_param_parser reads it: a params file (node names,
//! `ros__parameters`, nested keys joined by `.`) and a `-p name:=value` value, each scalar
//! typed by rcl's rules (plain `true`/`yes`/`on` are booleans, `strtoll`-style integers,
//! `strtod`-style doubles with `.inf` and `.nan`, anything quoted or `!!str` a string) and
//! each sequence an array of one type. The YAML grammar itself is yaml-rust2's.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use yaml_rust2::parser::{Event, MarkedEventReceiver, Parser};
use yaml_rust2::scanner::{Marker, TScalarStyle};

use super::params::Value;
use crate::error::{Error, Result};

/// A YAML document as a tree, scalars kept as written with whether they were quoted (or
/// tagged `!!str`), which decides their type.
#[derive(Clone, Debug)]
enum Node {
    Scalar { text: String, string: bool },
    Seq(Vec<Node>, usize),
    Map(Vec<(String, Node)>, usize),
}

#[derive(Default)]
struct Builder {
    stack: Vec<Node>,
    /// Keys waiting for their value, one per open map.
    keys: Vec<Option<String>>,
    done: Vec<Node>,
    error: Option<String>,
}

impl Builder {
    fn push_value(&mut self, v: Node) {
        let Some(top) = self.stack.last_mut() else {
            self.done.push(v);
            return;
        };
        match top {
            Node::Seq(items, _) => items.push(v),
            Node::Map(entries, _) => {
                let key = self.keys.last_mut().unwrap();
                match key.take() {
                    Some(k) => entries.push((k, v)),
                    None => match v {
                        Node::Scalar { text, .. } => *key = Some(text),
                        _ => {
                            self.error
                                .get_or_insert_with(|| "a mapping key that is not a scalar".into());
                        }
                    },
                }
            }
            Node::Scalar { .. } => unreachable!("scalars hold nothing"),
        }
    }
}

impl MarkedEventReceiver for Builder {
    fn on_event(&mut self, ev: Event, mark: Marker) {
        let line = mark.line();
        match ev {
            Event::Scalar(text, style, _, tag) => {
                let tagged_str = tag.as_ref().is_some_and(|t| t.suffix == "str");
                let quoted = matches!(
                    style,
                    TScalarStyle::SingleQuoted | TScalarStyle::DoubleQuoted
                );
                self.push_value(Node::Scalar {
                    text,
                    string: quoted || tagged_str,
                });
            }
            Event::SequenceStart(..) => self.stack.push(Node::Seq(vec![], line)),
            Event::MappingStart(..) => {
                self.stack.push(Node::Map(vec![], line));
                self.keys.push(None);
            }
            Event::SequenceEnd => {
                let n = self.stack.pop().unwrap();
                self.push_value(n);
            }
            Event::MappingEnd => {
                let n = self.stack.pop().unwrap();
                self.keys.pop();
                self.push_value(n);
            }
            Event::Alias(_) => {
                self.error.get_or_insert_with(|| {
                    format!("line {line}: YAML aliases are not read in parameter files")
                });
            }
            _ => {}
        }
    }
}

fn parse(text: &str, what: &str) -> Result<Vec<Node>> {
    let mut b = Builder::default();
    Parser::new_from_str(text)
        .load(&mut b, true)
        .map_err(|e| Error::Config(format!("{what}: YAML: {e}")))?;
    if let Some(e) = b.error {
        return Err(Error::Config(format!("{what}: {e}")));
    }
    Ok(b.done)
}

/// An integer as `strtoll(s, _, 0)` reads a whole string: decimal, `0x` hex, `0` octal.
fn integer(s: &str) -> Option<i64> {
    let (neg, body) = match s.as_bytes().first()? {
        b'-' => (true, &s[1..]),
        b'+' => (false, &s[1..]),
        _ => (false, s),
    };
    let (digits, radix) = if let Some(h) = body.strip_prefix("0x").or(body.strip_prefix("0X")) {
        (h, 16)
    } else if body.len() > 1 && body.starts_with('0') {
        (&body[1..], 8)
    } else {
        (body, 10)
    };
    if digits.is_empty() || !digits.chars().all(|c| c.is_digit(radix)) {
        return None;
    }
    let v = i128::from_str_radix(digits, radix).ok()?;
    i64::try_from(if neg { -v } else { v }).ok()
}

/// A scalar typed by rcl's rules (`get_value` in rcl_yaml_param_parser).
fn scalar(text: &str, string: bool) -> Value {
    if string {
        return Value::String(text.to_string());
    }
    match text {
        "Y" | "y" | "yes" | "Yes" | "YES" | "true" | "True" | "TRUE" | "on" | "On" | "ON" => {
            return Value::Bool(true);
        }
        "N" | "n" | "no" | "No" | "NO" | "false" | "False" | "FALSE" | "off" | "Off" | "OFF" => {
            return Value::Bool(false);
        }
        _ => {}
    }
    if let Some(i) = integer(text) {
        return Value::Integer(i);
    }
    let special = match text {
        ".nan" | ".NaN" | ".NAN" => Some(f64::NAN),
        ".inf" | ".Inf" | ".INF" | "+.inf" | "+.Inf" | "+.INF" => Some(f64::INFINITY),
        "-.inf" | "-.Inf" | "-.INF" => Some(f64::NEG_INFINITY),
        _ => None,
    };
    match special.or_else(|| text.parse::<f64>().ok()) {
        Some(d) => Value::Double(d),
        None => Value::String(text.to_string()),
    }
}

/// A YAML value as a parameter value: a scalar, or a sequence whose elements are all of
/// one scalar type (rcl refuses mixed sequences).
fn value(n: &Node, what: &str) -> Result<Value> {
    match n {
        Node::Scalar { text, string, .. } => Ok(scalar(text, *string)),
        Node::Map(_, line) => Err(Error::Config(format!(
            "{what}, line {}: a mapping is not a parameter value",
            line
        ))),
        Node::Seq(items, line) => {
            let vals = items
                .iter()
                .map(|i| match i {
                    Node::Scalar { text, string, .. } => Ok(scalar(text, *string)),
                    _ => Err(Error::Config(format!(
                        "{what}, line {line}: a sequence of sequences or mappings is not a \
                         parameter value"
                    ))),
                })
                .collect::<Result<Vec<_>>>()?;
            let mixed = || {
                Error::Config(format!(
                    "{what}, line {line}: the sequence's elements must all be of one type \
                     (bools, integers, doubles or strings), as rcl requires"
                ))
            };
            let all = |f: &dyn Fn(&Value) -> bool| vals.iter().all(f);
            Ok(if vals.is_empty() {
                Value::StringArray(vec![])
            } else if all(&|v| matches!(v, Value::Bool(_))) {
                Value::BoolArray(vals.iter().filter_map(Value::as_bool).collect())
            } else if all(&|v| matches!(v, Value::Integer(_))) {
                Value::IntegerArray(vals.iter().filter_map(Value::as_integer).collect())
            } else if all(&|v| matches!(v, Value::Double(_))) {
                Value::DoubleArray(vals.iter().filter_map(Value::as_double).collect())
            } else if all(&|v| matches!(v, Value::String(_))) {
                Value::StringArray(
                    vals.iter()
                        .filter_map(|v| v.as_str().map(String::from))
                        .collect(),
                )
            } else {
                return Err(mixed());
            })
        }
    }
}

/// `-p name:=VALUE`'s value, as rcl_parse_yaml_value reads it.
pub fn parse_value(text: &str, what: &str) -> Result<Value> {
    match parse(text, what)?.as_slice() {
        [] => Ok(Value::String(String::new())),
        [n] => value(n, what),
        _ => Err(Error::Config(format!(
            "{what}: more than one YAML document"
        ))),
    }
}

/// One node entry of a params file: the node name as written (`/**`, `/robot1/stepp`,
/// `stepp`) and its parameters in file order.
pub type NodeEntry = (String, Vec<(String, Value)>);

/// Parameters under `ros__parameters`, nested keys joined with `.`.
fn flatten(prefix: &str, n: &Node, out: &mut Vec<(String, Value)>, what: &str) -> Result<()> {
    match n {
        Node::Map(entries, _) => {
            for (k, v) in entries {
                let name = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                flatten(&name, v, out, what)?;
            }
            Ok(())
        }
        _ => {
            out.push((prefix.to_string(), value(n, what)?));
            Ok(())
        }
    }
}

/// Node names down to `ros__parameters` (nested keys are namespaces joined with `/`).
fn nodes(prefix: &str, n: &Node, out: &mut Vec<NodeEntry>, what: &str) -> Result<()> {
    let Node::Map(entries, line) = n else {
        return Err(Error::Config(format!(
            "{what}: expected node names mapping to `ros__parameters`, found a value"
        )));
    };
    for (k, v) in entries {
        if k == "ros__parameters" {
            if prefix.is_empty() {
                return Err(Error::Config(format!(
                    "{what}, line {line}: `ros__parameters` must be under a node name (e.g. /**)"
                )));
            }
            let mut params = vec![];
            flatten("", v, &mut params, what)?;
            out.push((prefix.to_string(), params));
        } else {
            let name = if prefix.is_empty() {
                k.clone()
            } else {
                format!("{prefix}/{k}")
            };
            nodes(&name, v, out, what)?;
        }
    }
    Ok(())
}

/// A params file's node entries, in file order.
pub fn parse_file_text(text: &str, what: &str) -> Result<Vec<NodeEntry>> {
    let mut out = vec![];
    for doc in parse(text, what)? {
        nodes("", &doc, &mut out, what)?;
    }
    Ok(out)
}

pub fn parse_file(path: &Path) -> Result<Vec<NodeEntry>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    parse_file_text(&text, &format!("params file {}", path.display()))
}

/// Whether a params file's node name matches the node `fqn`, as rclcpp's
/// `parameter_map_from` decides: a name without a leading `/` gets one, `/*` is one
/// namespace token, `/**` any number of them (none included).
pub fn node_matches(pattern: &str, fqn: &str) -> bool {
    let pattern = if pattern.starts_with('/') {
        pattern.to_string()
    } else {
        format!("/{pattern}")
    };
    let pat: Vec<&str> = pattern[1..].split('/').collect();
    let name: Vec<&str> = fqn.trim_start_matches('/').split('/').collect();
    fn go(p: &[&str], n: &[&str]) -> bool {
        match p.split_first() {
            None => n.is_empty(),
            Some((&"**", rest)) => (0..=n.len()).any(|k| go(rest, &n[k..])),
            Some((&"*", rest)) => !n.is_empty() && go(rest, &n[1..]),
            Some((seg, rest)) => n.first() == Some(seg) && go(rest, &n[1..]),
        }
    }
    go(&pat, &name)
}

/// Parameter values by name, each with where it came from (for messages).
pub type Resolved = BTreeMap<String, (Value, String)>;

/// Parameter values from `-p` rules and params files, for one node.
#[derive(Clone, Debug, Default)]
pub struct Overrides {
    /// Params files' node entries, in argv order, each file's in file order.
    pub files: Vec<(PathBuf, Vec<NodeEntry>)>,
    /// `-p [node:]name:=value` rules, in argv order.
    pub rules: Vec<(Option<String>, String, Value)>,
}

impl Overrides {
    /// What applies to the node `fqn` (named `node`): the files' matching entries merged
    /// as rcl merges them (one entry per node name, in order of first appearance, later
    /// values replacing earlier), then `-p` rules for this node (or any) over them.
    /// Each value says where it came from, for messages.
    pub fn resolve(&self, fqn: &str, node: &str) -> Resolved {
        let mut entries: Vec<(String, Resolved)> = vec![];
        for (path, nodes) in &self.files {
            for (name, params) in nodes {
                let i = match entries.iter().position(|(n, _)| n == name) {
                    Some(i) => i,
                    None => {
                        entries.push((name.clone(), BTreeMap::new()));
                        entries.len() - 1
                    }
                };
                for (k, v) in params {
                    let from = format!("{} ({name})", path.display());
                    entries[i].1.insert(k.clone(), (v.clone(), from));
                }
            }
        }
        let mut out = BTreeMap::new();
        for (name, params) in entries {
            if node_matches(&name, fqn) {
                out.extend(params);
            }
        }
        for (prefix, k, v) in &self.rules {
            if prefix.as_deref().is_none_or(|p| p == node || p == fqn) {
                out.insert(k.clone(), (v.clone(), format!("-p {k}")));
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scalars_are_typed_as_rcl_types_them() {
        let v = |s: &str| parse_value(s, "-p").unwrap();
        assert_eq!(v("true"), Value::Bool(true));
        assert_eq!(v("On"), Value::Bool(true));
        assert_eq!(v("no"), Value::Bool(false));
        assert_eq!(v("'true'"), Value::String("true".into()));
        assert_eq!(v("42"), Value::Integer(42));
        assert_eq!(v("0x10"), Value::Integer(16));
        assert_eq!(v("-7"), Value::Integer(-7));
        assert_eq!(v("0.5"), Value::Double(0.5));
        assert_eq!(v("1e3"), Value::Double(1000.0));
        assert_eq!(v("-.inf"), Value::Double(f64::NEG_INFINITY));
        assert_eq!(v("/camera/image"), Value::String("/camera/image".into()));
        assert_eq!(v("!!str 12"), Value::String("12".into()));
        assert_eq!(v("[1, 2, 3]"), Value::IntegerArray(vec![1, 2, 3]));
        assert_eq!(v("[0.5, 1.0]"), Value::DoubleArray(vec![0.5, 1.0]));
        assert_eq!(
            v("[a, 'b']"),
            Value::StringArray(vec!["a".into(), "b".into()])
        );
        assert!(parse_value("[1, a]", "-p").is_err(), "mixed types");
        assert!(parse_value("{a: 1}", "-p").is_err());
    }

    #[test]
    fn params_files_nest_node_names_and_parameters() {
        let text = "/**:\n  ros__parameters:\n    a: 1\n    cloud:\n      voxel: 0.1\n\
                    robot1:\n  front_stepp:\n    ros__parameters:\n      b: [x, z]\n";
        let e = parse_file_text(text, "f").unwrap();
        assert_eq!(e[0].0, "/**");
        assert_eq!(
            e[0].1,
            vec![
                ("a".into(), Value::Integer(1)),
                ("cloud.voxel".into(), Value::Double(0.1))
            ]
        );
        assert_eq!(e[1].0, "robot1/front_stepp");
        assert!(parse_file_text("ros__parameters:\n  a: 1\n", "f").is_err());
        for (p, n, want) in [
            ("/**", "/robot1/front_stepp", true),
            ("/**", "/stepp", true),
            ("/**/front_stepp", "/robot1/front_stepp", true),
            ("/**/front_stepp", "/front_stepp", true),
            ("/**/stepp", "/robot1/front_stepp", false),
            ("/robot1/front_stepp", "/robot1/front_stepp", true),
            ("robot1/front_stepp", "/robot1/front_stepp", true),
            ("front_stepp", "/robot1/front_stepp", false),
            ("stepp", "/stepp", true),
            ("/*/front_stepp", "/robot1/front_stepp", true),
            ("/*", "/robot1/front_stepp", false),
        ] {
            assert_eq!(node_matches(p, n), want, "{p} vs {n}");
        }
    }
}
