//! `stepp node` as a ROS 2 node is started: every flag of `node` is a declared parameter
//! (its long name with `-` as `_`, its help the description, its type from its parser),
//! and its value comes from the flag when given, else a `-p` rule, else a params file,
//! else the flag's default. The parameters from `-p` and params files become the flags
//! they stand for, and the command line is parsed again, so a value gets the same checks
//! and errors whichever way it came.

use std::any::TypeId;

use clap::ArgAction;
use clap::parser::ValueSource;
use stepp::robot::ros::args::RosArgs;
use stepp::robot::ros::names::Names;
use stepp::robot::ros::params::{Declared, Descriptor, TYPE_NAMES, Value, unknown};
use stepp::{Error, Result};

/// Flags of `node` that are not parameters: who the node is (ROS names it with `__node`
/// and `__ns`) and what the parameters themselves are.
const NOT_PARAMETERS: [&str; 5] = [
    "help",
    "node_name",
    "namespace",
    "print_params_file",
    "version",
];

/// One parameter as `node`'s flag defines it.
#[derive(Clone, Debug)]
pub struct ParamSpec {
    /// clap's id (the field name).
    pub id: String,
    pub name: String,
    pub long: String,
    pub ty: u8,
    pub description: String,
}

fn type_of(a: &clap::Arg) -> u8 {
    if matches!(a.get_action(), ArgAction::SetTrue) {
        return 1;
    }
    let t = a.get_value_parser().type_id();
    let ints = [
        TypeId::of::<usize>(),
        TypeId::of::<u64>(),
        TypeId::of::<u32>(),
        TypeId::of::<u16>(),
        TypeId::of::<i64>(),
        TypeId::of::<i32>(),
    ];
    let several = matches!(a.get_action(), ArgAction::Append);
    if several {
        // a flag given once per camera: a list parameter (one value: one camera)
        return if ints.iter().any(|i| t == *i) { 7 } else { 9 };
    }
    if ints.iter().any(|i| t == *i) {
        2
    } else if t == TypeId::of::<f64>() || t == TypeId::of::<f32>() {
        3
    } else {
        4
    }
}

/// The parameters `node` declares, in the order its flags are listed.
pub fn specs(node: &clap::Command) -> Vec<ParamSpec> {
    node.get_arguments()
        .filter(|a| !NOT_PARAMETERS.contains(&a.get_id().as_str()))
        .filter_map(|a| {
            let long = a.get_long()?.to_string();
            let help = a.get_help().map(|h| h.to_string()).unwrap_or_default();
            Some(ParamSpec {
                id: a.get_id().to_string(),
                name: long.replace('-', "_"),
                long,
                ty: type_of(a),
                description: help.split_whitespace().collect::<Vec<_>>().join(" "),
            })
        })
        .collect()
}

/// `argv` with the `-p` and params-file values of every parameter whose flag it does not
/// give appended as that flag; `matches` is a parse of `argv` with nothing required.
pub fn merge(
    argv: &[String],
    node: &clap::ArgMatches,
    specs: &[ParamSpec],
    ros: &RosArgs,
) -> Result<Vec<String>> {
    let name = node
        .get_one::<String>("node_name")
        .map_or(stepp::robot::ros::names::DEFAULT_NODE, |s| s.as_str());
    let ns = node
        .get_one::<String>("namespace")
        .map_or("/", |s| s.as_str());
    let names = Names::new(name, ns, ros.remaps.clone())?;
    let values = ros.overrides.resolve(&names.fully_qualified(), &names.node);
    let declared: Vec<&str> = specs.iter().map(|s| s.name.as_str()).collect();
    unknown(&values, &declared)?;
    let mut out = argv.to_vec();
    for s in specs {
        let Some((v, from)) = values.get(&s.name) else {
            continue;
        };
        if node.value_source(&s.id) == Some(ValueSource::CommandLine) {
            continue; // the flag wins
        }
        // an empty value (a params file listing every parameter) leaves it unset
        if v.as_str() == Some("") {
            continue;
        }
        let Some(typed) = v.coerce(s.ty) else {
            return Err(Error::Config(format!(
                "parameter {} (from {from}) is {} {}, but stepp node's {} is of type {}",
                s.name,
                TYPE_NAMES[v.type_id() as usize],
                v.describe(),
                s.name,
                TYPE_NAMES[s.ty as usize]
            )));
        };
        match typed {
            // a list: its flag once per value
            Value::StringArray(v) => out.extend(v.iter().map(|x| format!("--{}={x}", s.long))),
            Value::IntegerArray(v) => out.extend(v.iter().map(|x| format!("--{}={x}", s.long))),
            Value::Bool(true) => out.push(format!("--{}", s.long)),
            // false is the flags' default (and a flag cannot be given as false)
            Value::Bool(false) => {}
            v => out.push(format!(
                "--{}={}",
                s.long,
                v.as_flag_text().unwrap_or_default()
            )),
        }
    }
    Ok(out)
}

/// Each parameter's value as the final parse has it (its flag, a `-p` rule, a params
/// file, or its default; not set when it has none).
pub fn declared(node: &clap::ArgMatches, specs: &[ParamSpec]) -> Vec<Declared> {
    specs
        .iter()
        .map(|s| {
            let raw: Option<Vec<String>> = node
                .get_raw(&s.id)
                .map(|vs| vs.map(|v| v.to_string_lossy().into_owned()).collect());
            let list = raw.as_ref().map(|v| {
                v.iter()
                    .flat_map(|x| x.split(','))
                    .map(str::to_string)
                    .collect::<Vec<String>>()
            });
            let text = raw.map(|v| v.join(" "));
            let value = match (s.ty, text) {
                (9, Some(_)) => Value::StringArray(list.unwrap_or_default()),
                (7, Some(t)) => match list
                    .unwrap_or_default()
                    .iter()
                    .map(|x| x.parse())
                    .collect::<std::result::Result<Vec<i64>, _>>()
                {
                    Ok(v) => Value::IntegerArray(v),
                    Err(_) => Value::String(t),
                },
                (1, _) => Value::Bool(node.get_flag(&s.id)),
                (_, None) => Value::NotSet,
                (2, Some(t)) => t.parse().map_or(Value::String(t), Value::Integer),
                (3, Some(t)) => t.parse().map_or(Value::String(t), Value::Double),
                (_, Some(t)) => Value::String(t),
            };
            Declared {
                descriptor: Descriptor {
                    name: s.name.clone(),
                    ty: s.ty,
                    description: s.description.clone(),
                    additional_constraints: String::new(),
                    read_only: true,
                    float_range: (s.name == "threshold").then_some((0.0, 1.0, 0.0)),
                    integer_range: None,
                },
                value,
            }
        })
        .collect()
}

/// A value as YAML that rcl reads back as the same value and type.
fn yaml_value(v: &Value) -> String {
    let quote = |s: &str| format!("\"{}\"", s.replace('\\', "\\\\").replace('"', "\\\""));
    match v {
        Value::NotSet => "\"\"".into(),
        Value::Bool(b) => b.to_string(),
        Value::Integer(i) => i.to_string(),
        // always with a point, so that it reads back as a double
        Value::Double(d) if d.is_finite() && d.fract() == 0.0 => format!("{d:.1}"),
        Value::Double(d) => d.to_string(),
        Value::String(s) => quote(s),
        Value::StringArray(v) => format!(
            "[{}]",
            v.iter().map(|x| quote(x)).collect::<Vec<_>>().join(", ")
        ),
        Value::IntegerArray(v) => format!(
            "[{}]",
            v.iter()
                .map(|x| x.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
        other => quote(&other.as_flag_text().unwrap_or_default()),
    }
}

/// A params file of every parameter with `values` (config/stepp.yaml: the defaults;
/// empty, unset, is the flag's absence) and its description as a one-line comment, under
/// `/**` so that it applies whatever the node is named.
pub fn params_file(values: &[Declared], required: &[String]) -> String {
    let mut s = String::from(
        "# stepp node's parameters, each with its value and what it does (generated by\n\
         # `stepp node --print-params-file`, which prints them as flags, -p rules and params\n\
         # files resolve them). Empty: unset, as when the flag is not given.\n\
         # Live (settable while the node runs): threshold, overlay, status_s, adapt.\n\
         /**:\n  ros__parameters:\n",
    );
    for d in values {
        let p = &d.descriptor;
        let mut line = format!("    {}: {}", p.name, yaml_value(&d.value));
        let pad = 44usize.saturating_sub(line.len()).max(1);
        line.push_str(&" ".repeat(pad));
        let mut about = if p.description.is_empty() {
            "(see `stepp node --help`)".to_string()
        } else {
            p.description.clone()
        };
        if required.contains(&p.name) {
            about = format!("required. {about}");
        }
        s.push_str(&format!("{line}# {about}\n"));
    }
    s
}
