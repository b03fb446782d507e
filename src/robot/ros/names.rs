//! ROS 2 names as rcl resolves them: a node's name and namespace, topic names expanded
//! (`~/x` private to the node, `x` in its namespace, `/x` absolute) and then remapped by
//! the first `-r from:=to` rule that matches (rcl's `rcl_remap_topic_name`), and the
//! private output names (`~/cost`, and `~/<camera>/cost` for a node with several cameras).

use crate::error::{Error, Result};

/// The node's default name (`stepp node`; `ros2 run stepp stepp node` without `__node`).
pub const DEFAULT_NODE: &str = "stepp";

/// An output's private name, `~/<name>`: `/stepp/<name>` under the default name, and
/// `/<ns>/<node>/<name>` under `__ns` and `__node`.
pub fn private(output: &str) -> String {
    format!("~/{output}")
}

/// The private name of one camera's output, `~/<camera>/<name>` (a node serving several
/// cameras keeps each one's outputs apart).
pub fn camera_private(camera: &str, output: &str) -> String {
    format!("~/{camera}/{output}")
}

/// What a remap rule replaces.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum RemapKind {
    /// A topic or service name (`from:=to`).
    Name { from: String, to: String },
    /// `__node:=NAME` (also `__name`).
    NodeName(String),
    /// `__ns:=/NS`.
    Namespace(String),
}

/// One `-r [node:]from:=to` rule: `node`, when given, limits it to the node of that name.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Remap {
    pub node: Option<String>,
    pub kind: RemapKind,
}

/// A name token: letters, digits and underscores, not starting with a digit.
fn is_token(t: &str) -> bool {
    !t.is_empty()
        && !t.starts_with(|c: char| c.is_ascii_digit())
        && t.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
}

/// Whether `name` is a valid node name (rmw_validate_node_name).
pub fn valid_node_name(name: &str) -> bool {
    is_token(name)
}

/// Whether `ns` is a valid absolute namespace: `/` or `/a/b` (rmw_validate_namespace).
pub fn valid_namespace(ns: &str) -> bool {
    ns == "/" || (ns.starts_with('/') && ns[1..].split('/').all(is_token))
}

/// Whether `name` is a valid fully qualified topic name (rmw_validate_full_topic_name).
fn valid_full_name(name: &str) -> bool {
    name.len() > 1 && name.starts_with('/') && name[1..].split('/').all(is_token)
}

/// The node's identity and the rules its names go through.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Names {
    pub node: String,
    pub namespace: String,
    remaps: Vec<Remap>,
}

impl Names {
    /// `node` in `namespace`, after the first `__node` and `__ns` rules that apply to it
    /// (rules naming a node match the name it was given, as rcl's do). A relative
    /// namespace (launch_ros makes them absolute; a person may not) gets its leading `/`.
    pub fn new(node: &str, namespace: &str, remaps: Vec<Remap>) -> Result<Names> {
        let applies = |r: &&Remap| r.node.as_deref().is_none_or(|n| n == node);
        let name = remaps
            .iter()
            .filter(applies)
            .find_map(|r| match &r.kind {
                RemapKind::NodeName(n) => Some(n.clone()),
                _ => None,
            })
            .unwrap_or_else(|| node.to_string());
        let ns = remaps
            .iter()
            .filter(applies)
            .find_map(|r| match &r.kind {
                RemapKind::Namespace(n) => Some(n.clone()),
                _ => None,
            })
            .unwrap_or_else(|| namespace.to_string());
        let ns = match ns.trim_end_matches('/') {
            "" => "/".to_string(),
            n if n.starts_with('/') => n.to_string(),
            n => format!("/{n}"),
        };
        if !valid_node_name(&name) {
            return Err(Error::Config(format!(
                "node name '{name}' is not a valid ROS 2 node name (letters, digits and \
                 underscores, not starting with a digit)"
            )));
        }
        if !valid_namespace(&ns) {
            return Err(Error::Config(format!(
                "node name '{name}' in namespace '{namespace}': '{ns}' is not a valid ROS 2 \
                 namespace (/ or /a/b, tokens of letters, digits and underscores)"
            )));
        }
        Ok(Names {
            node: name,
            namespace: ns,
            remaps,
        })
    }

    /// `/ns/node`.
    pub fn fully_qualified(&self) -> String {
        match self.namespace.as_str() {
            "/" => format!("/{}", self.node),
            ns => format!("{ns}/{}", self.node),
        }
    }

    /// rcl's logger name: the fully qualified name without its leading `/`, dots for
    /// slashes (`robot1.front_stepp`).
    pub fn logger(&self) -> String {
        self.fully_qualified()[1..].replace('/', ".")
    }

    /// A name expanded as rcl_expand_topic_name does: `~` the node's fully qualified name,
    /// `{node}` and `{ns}` substituted, a relative name prefixed by the namespace; the
    /// result must be a valid fully qualified name.
    pub fn expand(&self, name: &str) -> Result<String> {
        let fq = self.fully_qualified();
        let ns = self.namespace.trim_end_matches('/');
        let mut s = if name == "~" {
            fq.clone()
        } else if let Some(rest) = name.strip_prefix("~/") {
            format!("{fq}/{rest}")
        } else {
            name.to_string()
        };
        s = s
            .replace("{node}", &self.node)
            .replace("{namespace}", ns)
            .replace("{ns}", ns);
        if !s.starts_with('/') {
            s = format!("{ns}/{s}");
        }
        if !valid_full_name(&s) {
            return Err(Error::Config(format!(
                "topic name '{name}' (expanded: '{s}') is not a valid ROS 2 name: tokens of \
                 letters, digits and underscores separated by '/', '~' only at the start"
            )));
        }
        Ok(s)
    }

    /// A topic (or service) name as the node uses it: expanded, then replaced by the first
    /// remap rule whose expanded `from` equals it (and whose node prefix, if any, is this
    /// node's name); the replacement is expanded too.
    pub fn resolve(&self, name: &str) -> Result<String> {
        let expanded = self.expand(name)?;
        for r in &self.remaps {
            if r.node.as_deref().is_some_and(|n| n != self.node) {
                continue;
            }
            if let RemapKind::Name { from, to } = &r.kind
                && self.expand(from)? == expanded
            {
                return self.expand(to);
            }
        }
        Ok(expanded)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rule(node: Option<&str>, kind: RemapKind) -> Remap {
        Remap {
            node: node.map(String::from),
            kind,
        }
    }

    #[test]
    fn names_expand_and_remap_as_rcl_does() {
        let n = Names::new(
            "stepp",
            "/",
            vec![
                rule(None, RemapKind::NodeName("front_stepp".into())),
                rule(None, RemapKind::Namespace("/robot1".into())),
                rule(
                    None,
                    RemapKind::Name {
                        from: "/tf".into(),
                        to: "tf".into(),
                    },
                ),
                rule(
                    Some("other"),
                    RemapKind::Name {
                        from: "/odom".into(),
                        to: "/nope".into(),
                    },
                ),
            ],
        )
        .unwrap();
        assert_eq!(n.fully_qualified(), "/robot1/front_stepp");
        assert_eq!(n.logger(), "robot1.front_stepp");
        assert_eq!(n.resolve("~/cloud").unwrap(), "/robot1/front_stepp/cloud");
        assert_eq!(
            n.resolve(&camera_private("front", "cost")).unwrap(),
            "/robot1/front_stepp/front/cost"
        );
        assert_eq!(n.resolve("camera/image").unwrap(), "/robot1/camera/image");
        assert_eq!(n.resolve("/tf").unwrap(), "/robot1/tf");
        assert_eq!(n.resolve("/odom").unwrap(), "/odom", "another node's rule");
        let d = Names::new(DEFAULT_NODE, "/", vec![]).unwrap();
        assert_eq!(d.resolve(&private("costmap")).unwrap(), "/stepp/costmap");
        assert_eq!(d.logger(), "stepp");
        assert!(d.resolve("a//b").is_err() && d.resolve("/1a").is_err());
        assert!(Names::new("1x", "/", vec![]).is_err());
        assert!(Names::new("x", "no slash", vec![]).is_err());
        assert_eq!(
            Names::new("x", "robot", vec![]).unwrap().namespace,
            "/robot"
        );
    }
}
