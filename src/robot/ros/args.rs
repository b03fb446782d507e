//! The ROS arguments on a node's command line, read as rcl's `rcl_parse_arguments` reads
//! them: everything between `--ros-args` and `--` (or the end; several such sections are
//! one), the rest left to the program. Understood: `-r`/`--remap [node:]from:=to` (with
//! `__node`/`__name` and `__ns`), `-p`/`--param [node:]name:=value` (a YAML value),
//! `--params-file FILE` (repeatable), `--log-level [logger:=]level` and
//! `--enable-rosout-logs`/`--disable-rosout-logs`; `-e`/`--enclave` are accepted with a
//! warning (stepp speaks no DDS security); anything else is an error that names it.

use std::path::PathBuf;

use super::names::{Remap, RemapKind, valid_namespace, valid_node_name};
use super::yaml::{self, Overrides};
use crate::error::{Error, Result};

/// rcutils' severities.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum LogLevel {
    Debug = 10,
    Info = 20,
    Warn = 30,
    Error = 40,
    Fatal = 50,
}

impl LogLevel {
    fn parse(s: &str) -> Option<LogLevel> {
        Some(match s.to_ascii_lowercase().as_str() {
            "debug" => LogLevel::Debug,
            "info" => LogLevel::Info,
            "warn" | "warning" => LogLevel::Warn,
            "error" => LogLevel::Error,
            "fatal" => LogLevel::Fatal,
            _ => return None,
        })
    }

    /// The `log` crate's filter for it (fatal records are errors there).
    pub fn filter(self) -> log::LevelFilter {
        match self {
            LogLevel::Debug => log::LevelFilter::Debug,
            LogLevel::Info => log::LevelFilter::Info,
            LogLevel::Warn => log::LevelFilter::Warn,
            LogLevel::Error | LogLevel::Fatal => log::LevelFilter::Error,
        }
    }
}

/// What the ROS arguments said.
#[derive(Clone, Debug, Default)]
pub struct RosArgs {
    pub remaps: Vec<Remap>,
    pub overrides: Overrides,
    /// `--log-level level` (the default logger's).
    pub log_level: Option<LogLevel>,
    /// `--log-level logger:=level`, in order.
    pub logger_levels: Vec<(String, LogLevel)>,
    /// `--disable-rosout-logs` (false) or `--enable-rosout-logs` (true).
    pub rosout: Option<bool>,
    /// Accepted but without effect here (said once at the start).
    pub warnings: Vec<String>,
}

/// Split a command line into the program's arguments and the ROS arguments.
pub fn split(argv: &[String]) -> (Vec<String>, Vec<String>) {
    let (mut mine, mut ros) = (vec![], vec![]);
    let mut in_ros = false;
    for a in argv {
        match (in_ros, a.as_str()) {
            (_, "--ros-args") => in_ros = true,
            (true, "--") => in_ros = false,
            (true, _) => ros.push(a.clone()),
            (false, _) => mine.push(a.clone()),
        }
    }
    (mine, ros)
}

fn bad(flag: &str, arg: &str, why: &str) -> Error {
    Error::Config(format!("--ros-args: '{flag} {arg}': {why}"))
}

/// `node:` in front of a rule, when the token before the first single `:` is a node name
/// (rcl's lexer: a token followed by `:` that is not `:=`).
fn node_prefix(rule: &str) -> (Option<String>, &str) {
    if let Some(i) = rule.find(':')
        && !rule[i..].starts_with(":=")
        && !rule[i..].starts_with("://")
        && valid_node_name(&rule[..i])
    {
        return (Some(rule[..i].to_string()), &rule[i + 1..]);
    }
    (None, rule)
}

fn remap(flag: &str, arg: &str) -> Result<Remap> {
    let (node, rest) = node_prefix(arg);
    let Some((from, to)) = rest.split_once(":=") else {
        return Err(bad(flag, arg, "a remap rule is [node:]from:=to"));
    };
    let kind = match from {
        "__node" | "__name" => {
            if !valid_node_name(to) {
                return Err(bad(flag, arg, &format!("'{to}' is not a valid node name")));
            }
            RemapKind::NodeName(to.to_string())
        }
        "__ns" => {
            if !valid_namespace(to) {
                return Err(bad(
                    flag,
                    arg,
                    &format!("'{to}' is not a fully qualified namespace (/ or /a/b)"),
                ));
            }
            RemapKind::Namespace(to.to_string())
        }
        _ if from.is_empty() || to.is_empty() || from.starts_with("__") => {
            return Err(bad(flag, arg, "a remap rule is [node:]from:=to"));
        }
        _ => {
            let strip = |s: &str| {
                s.strip_prefix("rostopic://")
                    .or(s.strip_prefix("rosservice://"))
                    .unwrap_or(s)
                    .to_string()
            };
            RemapKind::Name {
                from: strip(from),
                to: strip(to),
            }
        }
    };
    Ok(Remap { node, kind })
}

/// Parse the ROS arguments (what `split` set apart). Params files are read here, so a
/// missing or malformed one is an error before anything starts.
pub fn parse(ros: &[String]) -> Result<RosArgs> {
    let mut out = RosArgs::default();
    let mut it = ros.iter();
    while let Some(flag) = it.next() {
        let f = flag.as_str();
        let takes_value = matches!(
            f,
            "-r" | "--remap"
                | "-p"
                | "--param"
                | "--params-file"
                | "--log-level"
                | "-e"
                | "--enclave"
        );
        let arg = if takes_value {
            match it.next() {
                Some(a) => a.as_str(),
                None => {
                    return Err(Error::Config(format!(
                        "--ros-args: '{f}' at the end, without its value"
                    )));
                }
            }
        } else {
            ""
        };
        match f {
            "-r" | "--remap" => out.remaps.push(remap(f, arg)?),
            "-p" | "--param" => {
                let (node, rest) = node_prefix(arg);
                let Some((name, value)) = rest.split_once(":=") else {
                    return Err(bad(f, arg, "a parameter rule is [node:]name:=value"));
                };
                let ok = !name.is_empty()
                    && name
                        .split('.')
                        .all(|t| t.chars().all(|c| c.is_ascii_alphanumeric() || c == '_'));
                if !ok {
                    return Err(bad(f, arg, &format!("'{name}' is not a parameter name")));
                }
                let v = yaml::parse_value(value, &format!("--ros-args -p {arg}"))?;
                out.overrides.rules.push((node, name.to_string(), v));
            }
            "--params-file" => {
                let path = PathBuf::from(arg);
                let entries = yaml::parse_file(&path)?;
                out.overrides.files.push((path, entries));
            }
            "--log-level" => match arg.split_once(":=") {
                Some((logger, level)) if !logger.is_empty() => {
                    let l = LogLevel::parse(level)
                        .ok_or_else(|| bad(f, arg, "levels are debug, info, warn, error, fatal"))?;
                    out.logger_levels.push((logger.to_string(), l));
                }
                _ => {
                    out.log_level = Some(LogLevel::parse(arg).ok_or_else(|| {
                        bad(f, arg, "levels are debug, info, warn, error, fatal")
                    })?);
                }
            },
            "-e" | "--enclave" => out.warnings.push(format!(
                "--ros-args {f} {arg}: ignored: stepp speaks no DDS security (SROS 2), so an \
                 enclave does nothing here"
            )),
            "--enable-rosout-logs" => out.rosout = Some(true),
            "--disable-rosout-logs" => out.rosout = Some(false),
            other => {
                return Err(Error::Config(format!(
                    "--ros-args: '{other}' is not a ROS argument stepp understands (it reads \
                     -r/--remap, -p/--param, --params-file, --log-level, \
                     --enable-rosout-logs/--disable-rosout-logs, and accepts -e/--enclave)"
                )));
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::ros::params::Value;

    fn s(v: &[&str]) -> Vec<String> {
        v.iter().map(|x| x.to_string()).collect()
    }

    #[test]
    fn ros_args_are_split_and_parsed_as_rcl_does() {
        let (mine, ros) = split(&s(&[
            "node",
            "--frames",
            "3",
            "--ros-args",
            "-r",
            "__node:=a",
            "--",
            "--overlay",
            "--ros-args",
            "-p",
            "x:=1",
        ]));
        assert_eq!(mine, s(&["node", "--frames", "3", "--overlay"]));
        assert_eq!(ros, s(&["-r", "__node:=a", "-p", "x:=1"]));
        let a = parse(&s(&[
            "-r",
            "stepp:/odom:=/robot/odom",
            "--remap",
            "rostopic://image:=/cam/image",
            "-r",
            "__ns:=/robot1",
            "-p",
            "stepp:threshold:=0.5",
            "--param",
            "names:=[a, b]",
            "--log-level",
            "debug",
            "--log-level",
            "robot1.stepp:=warn",
            "-e",
            "/x",
            "--disable-rosout-logs",
        ]))
        .unwrap();
        assert_eq!(
            a.remaps[0],
            Remap {
                node: Some("stepp".into()),
                kind: RemapKind::Name {
                    from: "/odom".into(),
                    to: "/robot/odom".into()
                }
            }
        );
        assert_eq!(
            a.remaps[1].kind,
            RemapKind::Name {
                from: "image".into(),
                to: "/cam/image".into()
            }
        );
        assert_eq!(a.remaps[2].kind, RemapKind::Namespace("/robot1".into()));
        assert_eq!(
            a.overrides.rules[0],
            (Some("stepp".into()), "threshold".into(), Value::Double(0.5))
        );
        assert_eq!(
            a.overrides.rules[1].2,
            Value::StringArray(vec!["a".into(), "b".into()])
        );
        assert_eq!(a.log_level, Some(LogLevel::Debug));
        assert_eq!(
            a.logger_levels,
            vec![("robot1.stepp".into(), LogLevel::Warn)]
        );
        assert_eq!(a.rosout, Some(false));
        assert!(a.warnings[0].contains("enclave"));
        for (args, says) in [
            (&["--foo"][..], "'--foo' is not a ROS argument"),
            (&["-r"], "without its value"),
            (&["-r", "nope"], "from:=to"),
            (&["-r", "__ns:=relative"], "fully qualified"),
            (&["-r", "__node:=1bad"], "valid node name"),
            (&["-p", "x"], "name:=value"),
            (&["--log-level", "loud"], "levels are"),
            (
                &["--params-file", "/no/such/file.yaml"],
                "/no/such/file.yaml",
            ),
        ] {
            let e = parse(&s(args)).unwrap_err().to_string();
            assert!(e.contains(says), "{args:?}: {e}");
        }
    }
}
