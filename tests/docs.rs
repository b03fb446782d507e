//! The README and the book (docs/src, an mdBook) say what is there: every relative link
//! resolves (the file, and the heading an `#anchor` names), the book's links stay inside
//! the book (what `mdbook build` publishes), SUMMARY.md lists every chapter, and every
//! `stepp ...` command shown is one the CLI accepts: its subcommand exists and each flag it
//! uses is one that subcommand's `--help` lists. And `mdbook build docs` builds it without
//! a warning. The benchmark tables are what `scripts/bench_tables.py` writes from
//! benches/results (none typed by hand), and comments in src/ and shaders/ hold reasons, not
//! measured figures.

mod common;

use std::collections::{BTreeMap, HashMap};
use std::path::{Component, Path, PathBuf};
use std::process::Command;

use common::{Need, skip};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn book() -> PathBuf {
    root().join("docs/src")
}

/// README.md and every Markdown file of the book.
fn documents() -> Vec<PathBuf> {
    fn walk(d: &Path, out: &mut Vec<PathBuf>) {
        for e in std::fs::read_dir(d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(&p, out);
            } else if p.extension().is_some_and(|x| x == "md") {
                out.push(p);
            }
        }
    }
    let mut out = vec![root().join("README.md")];
    walk(&book(), &mut out);
    out.sort();
    out
}

/// A Markdown text taken apart: its prose (code spans and blocks cut out), its code (each
/// fenced or indented block, each inline span) and its headings' anchors.
struct Parsed {
    prose: String,
    code: Vec<String>,
    anchors: Vec<String>,
}

fn parse(text: &str) -> Parsed {
    let mut prose = String::new();
    let mut code = vec![];
    let mut anchors = vec![];
    let mut seen: HashMap<String, usize> = HashMap::new();
    let mut fence: Option<(String, String)> = None; // (marker, body)
    let mut indented: Option<String> = None;
    let mut blank_before = true;
    for line in text.lines() {
        let t = line.trim_start();
        if let Some((marker, body)) = &mut fence {
            if t.starts_with(marker.as_str()) {
                code.push(std::mem::take(body));
                fence = None;
            } else {
                body.push_str(line);
                body.push('\n');
            }
            continue;
        }
        if t.starts_with("```") || t.starts_with("~~~") {
            let marker: String = t
                .chars()
                .take_while(|&c| c == t.as_bytes()[0] as char)
                .collect();
            fence = Some((marker, String::new()));
            continue;
        }
        let is_indented = line.starts_with("    ") || line.starts_with('\t');
        if is_indented && (blank_before || indented.is_some()) && !t.is_empty() {
            let body = indented.get_or_insert_with(String::new);
            body.push_str(t);
            body.push('\n');
            continue;
        }
        if t.is_empty() {
            if let Some(b) = &mut indented {
                b.push('\n');
            }
        } else if let Some(b) = indented.take() {
            code.push(b);
        }
        blank_before = t.is_empty();
        if let Some(h) = t.strip_prefix('#') {
            let h = h.trim_start_matches('#');
            if h.starts_with(' ') {
                let id = anchor_of(h);
                let n = seen.entry(id.clone()).or_insert(0);
                anchors.push(if *n == 0 { id } else { format!("{id}-{n}") });
                *n += 1;
            }
        }
        prose.push_str(line);
        prose.push('\n');
    }
    if let Some(b) = indented {
        code.push(b);
    }
    // inline code spans: a run of n backticks up to the next run of exactly n
    let chars: Vec<char> = prose.chars().collect();
    let mut rest = String::new();
    let mut i = 0;
    while i < chars.len() {
        if chars[i] != '`' {
            rest.push(chars[i]);
            i += 1;
            continue;
        }
        let n = chars[i..].iter().take_while(|&&c| c == '`').count();
        let mut j = i + n;
        let close = loop {
            if j >= chars.len() {
                break None;
            }
            if chars[j] == '`' {
                let m = chars[j..].iter().take_while(|&&c| c == '`').count();
                if m == n {
                    break Some(j);
                }
                j += m;
            } else {
                j += 1;
            }
        };
        match close {
            Some(j) => {
                let span: String = chars[i + n..j].iter().collect();
                code.push(span.replace('\n', " ").trim().to_string());
                rest.push_str("CODE");
                i = j + n;
            }
            None => {
                rest.extend(&chars[i..i + n]);
                i += n;
            }
        }
    }
    Parsed {
        prose: rest,
        code,
        anchors,
    }
}

/// A heading's anchor as mdBook and GitHub make it: its text without Markdown marks,
/// lower case, spaces to `-`, only letters, digits, `-` and `_` kept.
fn anchor_of(heading: &str) -> String {
    // a link in a heading counts by its text
    let mut text = String::new();
    let mut chars = heading.trim().chars().peekable();
    while let Some(c) = chars.next() {
        if c == ']' && chars.peek() == Some(&'(') {
            for d in chars.by_ref() {
                if d == ')' {
                    break;
                }
            }
        } else if !matches!(c, '[' | '`' | '*') {
            text.push(c);
        }
    }
    text.trim()
        .chars()
        .filter_map(|c| {
            if c.is_alphanumeric() || c == '_' || c == '-' {
                Some(c.to_lowercase().next().unwrap())
            } else if c.is_whitespace() {
                Some('-')
            } else {
                None
            }
        })
        .collect()
}

/// The targets of the Markdown links and images (`[t](x)`, `![t](x)`) and HTML `src=` /
/// `href=` attributes in prose.
fn links(prose: &str) -> Vec<String> {
    let mut out = vec![];
    let mut rest = prose;
    while let Some(i) = rest.find("](") {
        let after = &rest[i + 2..];
        let end = after
            .find(|c: char| c == ')' || c.is_whitespace())
            .unwrap_or(after.len());
        out.push(
            after[..end]
                .trim_matches(|c| c == '<' || c == '>')
                .to_string(),
        );
        rest = &after[end..];
    }
    for attr in ["src=\"", "href=\""] {
        let mut rest = prose;
        while let Some(i) = rest.find(attr) {
            let after = &rest[i + attr.len()..];
            let end = after.find('"').unwrap_or(after.len());
            out.push(after[..end].to_string());
            rest = &after[end..];
        }
    }
    out
}

/// `a/b/../c` -> `a/c`, without touching the disk.
fn normalise(p: &Path) -> PathBuf {
    let mut out = PathBuf::new();
    for c in p.components() {
        match c {
            Component::ParentDir => {
                out.pop();
            }
            Component::CurDir => {}
            c => out.push(c),
        }
    }
    out
}

/// What is wrong with the links of `text`, a document at `path`: each broken one named.
fn check_links(
    path: &Path,
    text: &str,
    anchors_of: &mut dyn FnMut(&Path) -> Vec<String>,
) -> Vec<String> {
    let parsed = parse(text);
    let in_book = path.starts_with(book());
    let mut bad = vec![];
    for link in links(&parsed.prose) {
        if link.is_empty() || link.contains("://") || link.starts_with("mailto:") {
            continue;
        }
        let (file, anchor) = match link.split_once('#') {
            Some((f, a)) => (f, Some(a)),
            None => (link.as_str(), None),
        };
        let target = if file.is_empty() {
            path.to_path_buf()
        } else {
            normalise(&path.parent().unwrap().join(file))
        };
        let name = format!(
            "{}: {link}",
            path.strip_prefix(root()).unwrap_or(path).display()
        );
        if !target.exists() {
            bad.push(format!("{name}: no such file"));
            continue;
        }
        if in_book && !target.starts_with(book()) {
            bad.push(format!(
                "{name}: outside the book (mdbook publishes docs/src only)"
            ));
            continue;
        }
        if let Some(a) = anchor
            && target.extension().is_some_and(|x| x == "md")
            && !anchors_of(&target).iter().any(|x| x == a)
        {
            bad.push(format!("{name}: no heading with that anchor"));
        }
    }
    bad
}

/// What `stepp ... --help` says: subcommands, and flags (`--name`).
struct Help {
    commands: Vec<String>,
    flags: Vec<String>,
}

fn help<'a>(
    cache: &'a mut BTreeMap<Vec<String>, Option<Help>>,
    path: &[String],
) -> Option<&'a Help> {
    cache
        .entry(path.to_vec())
        .or_insert_with(|| {
            let o = Command::new(env!("CARGO_BIN_EXE_stepp"))
                .args(path)
                .arg("--help")
                .output()
                .unwrap();
            if !o.status.success() {
                return None;
            }
            let text = String::from_utf8_lossy(&o.stdout).into_owned();
            let mut commands = vec![];
            let mut in_commands = false;
            let mut flags = vec![];
            for l in text.lines() {
                if l == "Commands:" {
                    in_commands = true;
                    continue;
                }
                if in_commands {
                    match l
                        .strip_prefix("  ")
                        .and_then(|r| r.split_whitespace().next())
                    {
                        Some(c) if !l.starts_with("   ") => commands.push(c.to_string()),
                        _ => in_commands = false,
                    }
                }
                let t = l.trim_start();
                let t = t.strip_prefix("-h, ").unwrap_or(t);
                let t = if t.len() > 4 && t.as_bytes()[0] == b'-' && &t[2..4] == ", " {
                    &t[4..]
                } else {
                    t
                };
                if let Some(f) = t.strip_prefix("--") {
                    let f: String = f
                        .chars()
                        .take_while(|c| c.is_ascii_alphanumeric() || *c == '-')
                        .collect();
                    flags.push(f);
                }
            }
            Some(Help { commands, flags })
        })
        .as_ref()
}

/// Each `stepp SUBCOMMAND ...` (or `cargo run [--release] -- SUBCOMMAND ...`) in a piece of
/// code: the words from the subcommand to the end of its command line.
fn commands_in(code: &str) -> Vec<String> {
    let joined = code.replace("\\\n", " ");
    let mut out = vec![];
    for line in joined.lines() {
        let line = line
            .replace("cargo run --release -- ", "stepp ")
            .replace("cargo run -- ", "stepp ");
        let mut from = 0;
        while let Some(i) = line[from..].find("stepp ") {
            let at = from + i;
            from = at + 6;
            let before = line[..at].chars().next_back();
            if before.is_some_and(|c| c.is_alphanumeric() || matches!(c, '_' | '-' | '.' | ':')) {
                continue;
            }
            // the ROS 2 package's name (`ros2 run stepp stepp node`), not the command
            if ["ros2 run ", "ros2 launch ", "ros2 pkg prefix "]
                .iter()
                .any(|p| line[..at].ends_with(p))
            {
                continue;
            }
            let rest = &line[at + 6..];
            if !rest.starts_with(|c: char| c.is_ascii_lowercase()) {
                continue;
            }
            // the command ends where the shell line does (`&&`, `;`, a comment) or where
            // a comment's code span does
            let end = [" && ", "; ", " #", "`"]
                .iter()
                .filter_map(|s| rest.find(s))
                .min()
                .unwrap_or(rest.len());
            out.push(rest[..end].to_string());
        }
    }
    out
}

/// What is wrong with a command line `cmd` (after `stepp `), else None.
fn check_command(cache: &mut BTreeMap<Vec<String>, Option<Help>>, cmd: &str) -> Option<String> {
    let words: Vec<&str> = cmd.split_whitespace().collect();
    let mut path = vec![words[0].to_string()];
    let top = help(cache, &[]).expect("stepp --help");
    if !top.commands.contains(&path[0]) {
        return Some(format!("`stepp {cmd}`: stepp has no command {}", path[0]));
    }
    // a nested subcommand (`weights fetch`)
    let nested = help(cache, &path)?.commands.clone();
    if let Some(w) = words.get(1)
        && !nested.is_empty()
        && w.starts_with(|c: char| c.is_ascii_lowercase())
    {
        if !nested.iter().any(|c| c == w) {
            return Some(format!(
                "`stepp {cmd}`: stepp {} has no command {w}",
                path[0]
            ));
        }
        path.push(w.to_string());
    }
    let flags = &help(cache, &path)?.flags;
    for w in &words[path.len()..] {
        let w = w.trim_start_matches(['[', '(', '|']);
        if w == "--ros-args" || w == "--" {
            break; // what follows is ROS's, or the program's
        }
        let Some(f) = w.strip_prefix("--") else {
            continue;
        };
        let f: String = f
            .chars()
            .take_while(|c| c.is_ascii_alphanumeric() || *c == '-')
            .collect();
        if f.starts_with(|c: char| c.is_ascii_alphabetic()) && !flags.contains(&f) {
            return Some(format!(
                "`stepp {cmd}`: stepp {} has no flag --{f}",
                path.join(" ")
            ));
        }
    }
    None
}

fn anchors_from_disk(
    cache: &mut HashMap<PathBuf, Vec<String>>,
) -> impl FnMut(&Path) -> Vec<String> + '_ {
    move |p: &Path| {
        cache
            .entry(p.to_path_buf())
            .or_insert_with(|| parse(&std::fs::read_to_string(p).unwrap_or_default()).anchors)
            .clone()
    }
}

#[test]
fn every_relative_link_resolves() {
    let mut cache = HashMap::new();
    let mut anchors = anchors_from_disk(&mut cache);
    let mut bad = vec![];
    for d in documents() {
        bad.extend(check_links(
            &d,
            &std::fs::read_to_string(&d).unwrap(),
            &mut anchors,
        ));
    }
    assert!(bad.is_empty(), "broken links:\n{}", bad.join("\n"));
}

#[test]
fn every_command_shown_is_one_the_cli_accepts() {
    let mut cache = BTreeMap::new();
    let mut bad = vec![];
    let mut checked = 0;
    for d in documents() {
        let name = d.strip_prefix(root()).unwrap().display().to_string();
        for code in parse(&std::fs::read_to_string(&d).unwrap()).code {
            for cmd in commands_in(&code) {
                checked += 1;
                if let Some(why) = check_command(&mut cache, &cmd) {
                    bad.push(format!("{name}: {why}"));
                }
            }
        }
    }
    assert!(
        bad.is_empty(),
        "commands the CLI does not accept:\n{}",
        bad.join("\n")
    );
    // the README and the book show well over a hundred; far fewer means the scan broke
    assert!(checked > 100, "only {checked} commands found");
}

#[test]
fn the_summary_lists_every_chapter() {
    let summary = std::fs::read_to_string(book().join("SUMMARY.md")).unwrap();
    let listed: Vec<PathBuf> = links(&parse(&summary).prose)
        .iter()
        .map(|l| normalise(&book().join(l)))
        .collect();
    let missing: Vec<String> = documents()
        .into_iter()
        .filter(|d| d.starts_with(book()) && !d.ends_with("SUMMARY.md") && !listed.contains(d))
        .map(|d| d.strip_prefix(book()).unwrap().display().to_string())
        .collect();
    assert!(
        missing.is_empty(),
        "docs/src files SUMMARY.md does not list (mdbook would leave them out): {}",
        missing.join(", ")
    );
}

/// The checks above find what they are for: a link to no file, an anchor no heading has, a
/// book link out of the book, a made-up subcommand and a made-up flag; and pass what is
/// right beside them.
#[test]
fn the_checks_catch_a_broken_link_and_a_made_up_flag() {
    let probe = book().join("probe.md");
    let text = "# Probe\n\n## A `stepp run` heading\n\n\
        [ok](install.md) [ok](#a-stepp-run-heading) [ok](reference/commands.md)\n\
        [gone](no-such-chapter.md) [anchor](install.md#no-such-heading)\n\
        [out](../../Cargo.toml)\n\n\
        Run `stepp run --bag b.mcap --model m --out o.mcap` or\n\n\
        ```sh\nstepp run --bag b.mcap --frobnicate \\\n    --out o.mcap\nstepp teleport --fast\n\
        cargo run --release -- weights fetch --dir d\ncargo run --release -- weights pull\n```\n";
    let mut cache = HashMap::new();
    let mut anchors_disk = anchors_from_disk(&mut cache);
    let mut anchors = |p: &Path| {
        if p == probe {
            parse(text).anchors
        } else {
            anchors_disk(p)
        }
    };
    std::fs::write(&probe, text).unwrap();
    let bad = check_links(&probe, text, &mut anchors);
    std::fs::remove_file(&probe).unwrap();
    assert_eq!(bad.len(), 3, "{bad:#?}");
    assert!(
        bad[0].contains("no-such-chapter.md: no such file"),
        "{bad:#?}"
    );
    assert!(
        bad[1].contains("install.md#no-such-heading: no heading"),
        "{bad:#?}"
    );
    assert!(bad[2].contains("outside the book"), "{bad:#?}");

    let mut help_cache = BTreeMap::new();
    let found: Vec<(String, Option<String>)> = parse(text)
        .code
        .iter()
        .flat_map(|c| commands_in(c))
        .map(|c| {
            let why = check_command(&mut help_cache, &c);
            (c, why)
        })
        .collect();
    let verdict = |start: &str| {
        let hits: Vec<_> = found.iter().filter(|(c, _)| c.starts_with(start)).collect();
        assert_eq!(hits.len(), 1, "{start}: {found:#?}");
        hits[0].1.clone()
    };
    assert_eq!(found.len(), 6, "{found:#?}");
    assert_eq!(verdict("run --bag b.mcap --model"), None);
    assert!(
        found.iter().any(|(c, w)| c == "run" && w.is_none()),
        "{found:#?}"
    );
    assert_eq!(verdict("weights fetch"), None);
    let why = |start: &str| verdict(start).unwrap_or_default();
    assert!(why("run --bag b.mcap --frob").contains("no flag --frobnicate"));
    assert!(why("teleport").contains("no command teleport"));
    assert!(why("weights pull").contains("weights has no command pull"));
}

/// `mdbook build docs` (into a folder of its own) succeeds without a warning. mdbook is
/// `STEPP_MDBOOK`, else `mdbook` on PATH; `scripts/test` requires it where it finds one.
#[test]
fn the_book_builds_without_warnings() {
    let mdbook =
        std::env::var_os("STEPP_MDBOOK").map_or_else(|| PathBuf::from("mdbook"), PathBuf::from);
    let version = match Command::new(&mdbook).arg("--version").output() {
        Ok(o) if o.status.success() => String::from_utf8_lossy(&o.stdout).trim().to_string(),
        other => {
            let why = other.map_or_else(|e| e.to_string(), |o| format!("exit {}", o.status));
            skip(
                Need::Mdbook,
                &format!(
                    "no mdbook ({}: {why}): cargo install mdbook --version 0.5.4 --locked",
                    mdbook.display()
                ),
            );
            return;
        }
    };
    assert!(
        version.starts_with("mdbook v0.5"),
        "{version}: the book is written for mdbook 0.5"
    );
    let out = Path::new(env!("CARGO_TARGET_TMPDIR")).join("book");
    let o = Command::new(&mdbook)
        .arg("build")
        .arg(root().join("docs"))
        .arg("--dest-dir")
        .arg(&out)
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "mdbook build docs failed:\n{log}");
    let warnings: Vec<&str> = log
        .lines()
        .filter(|l| l.contains("WARN") || l.contains("ERROR"))
        .collect();
    assert!(
        warnings.is_empty(),
        "mdbook build docs warned:\n{}",
        warnings.join("\n")
    );
    assert!(out.join("architecture.html").is_file(), "{log}");
}

/// Runs `scripts/bench_tables.py` (Python 3's standard library only) on a repository.
fn bench_tables(root: &Path, args: &[&str]) -> (i32, String, String) {
    let o = Command::new("python3")
        .arg(root.join("scripts/bench_tables.py"))
        .args(args)
        .arg("--root")
        .arg(root)
        .output()
        .expect("python3 (scripts/bench_tables.py writes the book's benchmark tables)");
    (
        o.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

/// Every benchmark table of the book is what `scripts/bench_tables.py` writes from the
/// results files its marker names: a figure typed into a table, or a results file changed
/// without its table, fails here.
#[test]
fn the_benchmark_tables_are_what_the_results_files_make() {
    let (rc, out, err) = bench_tables(&root(), &["--check"]);
    assert_eq!(
        rc, 0,
        "the book's benchmark tables differ from benches/results (run python3 \
         scripts/bench_tables.py; change a figure by re-measuring):\n{out}{err}"
    );
    let tables: usize = out
        .split_whitespace()
        .nth(1)
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("{out}"));
    assert!(tables >= 7, "{out}");
}

/// A figure, wherever a chapter shows one in a table with a unit in its header (ms,
/// GFLOP/s, frames/s), sits in a generated table: a benchmark table typed by hand fails
/// here, even one with no marker around it.
#[test]
fn no_benchmark_table_is_typed_by_hand() {
    let mut typed = vec![];
    for doc in documents() {
        let text = std::fs::read_to_string(&doc).unwrap();
        let mut generated = false;
        let mut header = true;
        for (i, line) in text.lines().enumerate() {
            if line.starts_with("<!-- bench-table ") {
                generated = true;
            } else if line == "<!-- /bench-table -->" {
                generated = false;
            }
            let row = line.starts_with('|');
            let unit = ["ms", "GFLOP/s", "frames/s"]
                .iter()
                .any(|u| line.split(['|', ' ', '(', ')']).any(|w| w == *u));
            if row && header && unit && !generated {
                typed.push(format!("{}:{}: {line}", doc.display(), i + 1));
            }
            header = !row;
        }
    }
    assert!(
        typed.is_empty(),
        "benchmark tables typed by hand (put the figures in benches/results/*.json and mark \
         the table for scripts/bench_tables.py):\n{}",
        typed.join("\n")
    );
}

/// The check finds what it is for, on a copy of the book and the results: a figure edited
/// in a table (exit 1, the diff shown), which the generator then writes back; a figure
/// changed in a results file; and a results file without its date (exit 2, named).
#[test]
fn the_table_check_catches_an_edited_figure_and_a_file_without_its_date() {
    let copy = std::env::temp_dir().join(format!("stepp-docs-tables-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&copy);
    for dir in ["docs/src", "benches/results", "scripts"] {
        let to = copy.join(dir);
        std::fs::create_dir_all(&to).unwrap();
        for e in std::fs::read_dir(root().join(dir)).unwrap() {
            let p = e.unwrap().path();
            let keep = p.extension().is_some_and(|x| x == "md" || x == "json")
                || p.ends_with("bench_tables.py");
            if p.is_file() && keep {
                std::fs::copy(&p, to.join(p.file_name().unwrap())).unwrap();
            }
        }
    }
    let chapter = copy.join("docs/src/performance.md");
    let results = copy.join("benches/results/cpu-lavapipe-2026-12-14.json");
    let (text, json) = (
        std::fs::read_to_string(&chapter).unwrap(),
        std::fs::read_to_string(&results).unwrap(),
    );
    assert_eq!(bench_tables(&copy, &["--check"]).0, 0);

    let row = "| wgpu | 224 | f16 | 741 | 16.5 |";
    assert!(text.contains(row), "the 2026-12-14 table's first row moved");
    std::fs::write(
        &chapter,
        text.replace(row, "| wgpu | 224 | f16 | 700 | 16.5 |"),
    )
    .unwrap();
    let (rc, out, err) = bench_tables(&copy, &["--check"]);
    assert_eq!(rc, 1, "{out}{err}");
    assert!(out.contains("-| wgpu | 224 | f16 | 700 |"), "{out}");
    assert!(out.contains("+| wgpu | 224 | f16 | 741 |"), "{out}");
    assert!(err.contains("docs/src/performance.md"), "{err}");
    assert_eq!(bench_tables(&copy, &[]).0, 0);
    assert_eq!(std::fs::read_to_string(&chapter).unwrap(), text);

    let figure = "\"backbone_min_ms\": 741,";
    assert!(json.contains(figure), "{json}");
    std::fs::write(
        &results,
        json.replace(figure, "\"backbone_min_ms\": 702.4,"),
    )
    .unwrap();
    let (rc, out, _) = bench_tables(&copy, &["--check"]);
    assert_eq!(rc, 1, "{out}");
    assert!(out.contains("+| wgpu | 224 | f16 | 702 |"), "{out}");

    let date = "\"date\": \"2026-12-14\",";
    assert!(json.contains(date), "{json}");
    std::fs::write(&results, json.replace(date, "")).unwrap();
    let (rc, out, err) = bench_tables(&copy, &["--check"]);
    assert_eq!(rc, 2, "{out}{err}");
    assert!(
        err.contains("cpu-lavapipe-2026-12-14.json has no `date`"),
        "{err}"
    );
    std::fs::remove_dir_all(&copy).unwrap();
}

/// The tables read only fields that `stepp bench --json` writes (src/bench.rs, and the CLI's
/// machine, date and command), so that a re-measured run's file drops into
/// benches/results as it is: renaming a field there fails here.
#[test]
fn the_tables_read_fields_stepp_bench_writes() {
    let (rc, out, err) = bench_tables(&root(), &["--fields"]);
    assert_eq!(rc, 0, "{err}");
    let written = std::fs::read_to_string(root().join("src/bench.rs")).unwrap()
        + &std::fs::read_to_string(root().join("src/cli/tools.rs")).unwrap();
    let fields: Vec<&str> = out.lines().collect();
    assert!(fields.len() > 20, "{out}");
    let missing: Vec<&&str> = fields
        .iter()
        .filter(|f| !written.contains(&format!("\"{f}\"")))
        .collect();
    assert!(
        missing.is_empty(),
        "fields the tables read that stepp bench --json does not write: {missing:?}"
    );
}

/// Why a comment names a measured figure: a date, a rate, a time against another time, a
/// ratio of speeds, a memory use seen. None: the line holds none of these.
fn measured_figure(comment: &str) -> Option<&'static str> {
    let words: Vec<&str> = comment
        .split(|c: char| c.is_whitespace() || "(),;:".contains(c))
        .map(|w| w.trim_end_matches('.'))
        .filter(|w| !w.is_empty())
        .collect();
    let number = |w: &str| {
        let w = w.trim_start_matches('~');
        !w.is_empty()
            && w.chars().next().unwrap().is_ascii_digit()
            && w.chars().all(|c| c.is_ascii_digit() || ".-".contains(c))
    };
    let date = |w: &str| {
        let p: Vec<&str> = w.split('-').collect();
        p.len() == 3 && p[0].len() == 4 && p.iter().all(|x| x.parse::<u32>().is_ok())
    };
    for (i, w) in words.iter().enumerate() {
        let next = words.get(i + 1).copied().unwrap_or("");
        let after = words.get(i + 2).copied().unwrap_or("");
        if date(w) && w.starts_with("20") {
            return Some("a date");
        }
        if number(w) && next == "GFLOP/s" {
            return Some("a rate in GFLOP/s");
        }
        let soon = &words[(i + 2).min(words.len())..(i + 5).min(words.len())];
        if number(w) && next == "ms" && soon.iter().any(|x| ["against", "vs"].contains(x)) {
            return Some("a time against another");
        }
        if ["against", "vs"].contains(w) && number(next) && after == "ms" {
            return Some("a time against another");
        }
        let ratio = w.strip_suffix('x').is_some_and(number);
        if ratio && ["faster", "slower"].contains(&next) {
            return Some("a ratio of speeds");
        }
        if *w == "about" && number(next) && ["MB", "MiB", "GB"].contains(&after) {
            return Some("a memory use seen");
        }
    }
    None
}

/// Comments in src/ and shaders/ say why; the measurements behind them live in the book
/// (Performance, "Figures behind the code's choices") or in benches/results, where a
/// re-measurement changes them. A dated or measured figure in a comment fails here; the
/// probe lines check that the patterns find what they are for.
#[test]
fn source_comments_keep_reasons_not_measured_figures() {
    for (line, found) in [
        (
            "// 262-277 ms per layer against 296-300 on the register kernel",
            true,
        ),
        ("/// the same run, 2026-12-17)", true),
        ("// 12 x 16 ran at 19.7 GFLOP/s, 16 x 16 spilled", true),
        ("// native SLIC was 7x slower beside them", true),
        (
            "/// 400 maps with nobody subscribed held about 400 MB",
            true,
        ),
        (
            "/// the window pass, the faster on lavapipe: 215 vs 387 ms",
            true,
        ),
        (
            "/// TF, image and depth every 100 ms; one seed aligned",
            false,
        ),
        (
            "/// cost = 0.35 x error / p95: an error 2.9x that of walked terrain costs 1",
            false,
        ),
        ("/// under 100 MiB, safetensors' own limit", false),
    ] {
        assert_eq!(measured_figure(line).is_some(), found, "{line}");
    }
    let mut found = vec![];
    let mut files = vec![];
    fn walk(d: &Path, out: &mut Vec<PathBuf>) {
        for e in std::fs::read_dir(d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(&p, out);
            } else if p.extension().is_some_and(|x| x == "rs" || x == "wgsl") {
                out.push(p);
            }
        }
    }
    walk(&root().join("src"), &mut files);
    walk(&root().join("shaders"), &mut files);
    files.sort();
    for f in &files {
        for (i, line) in std::fs::read_to_string(f).unwrap().lines().enumerate() {
            let Some(at) = line.find("//") else { continue };
            if let Some(why) = measured_figure(&line[at..]) {
                let rel = f.strip_prefix(root()).unwrap().display();
                found.push(format!("{rel}:{}: {why}: {}", i + 1, line.trim()));
            }
        }
    }
    assert!(
        found.is_empty(),
        "measured figures in comments (move them to docs/src/performance.md or \
         benches/results and keep the reason):\n{}",
        found.join("\n")
    );
}

/// What `stepp bench --json` writes makes the tables as it is: the fixture is a real run's
/// file (`stepp bench --seeded-weights --backends wgpu,onnx --sizes 224 --precision f32
/// --frames 2 --batch-sizes 0`, debug build on a loaded 2-core machine: a format, not a
/// figure anyone reads), dropped into a copy's benches/results and named by markers.
#[test]
fn a_stepp_bench_json_makes_the_tables_as_it_is() {
    let copy = std::env::temp_dir().join(format!("stepp-docs-bench-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&copy);
    for dir in ["docs/src", "benches/results", "scripts"] {
        std::fs::create_dir_all(copy.join(dir)).unwrap();
    }
    std::fs::copy(
        root().join("scripts/bench_tables.py"),
        copy.join("scripts/bench_tables.py"),
    )
    .unwrap();
    let run = "benches/results/run.json";
    std::fs::copy(
        root().join("tests/fixtures/bench/stepp-bench-224-f32.json"),
        copy.join(run),
    )
    .unwrap();
    let chapter = copy.join("docs/src/t.md");
    let kinds = ["backbone", "kernels", "slic", "adaptation", "cpu-only"];
    let text: String = kinds
        .iter()
        .map(|k| format!("<!-- bench-table {k} {run} -->\n<!-- /bench-table -->\n\n"))
        .collect();
    std::fs::write(&chapter, text).unwrap();
    let (rc, out, err) = bench_tables(&copy, &[]);
    assert_eq!(rc, 0, "{out}{err}");
    let tables = std::fs::read_to_string(&chapter).unwrap();
    for row in [
        "| wgpu | 224 | f32 | 3260 | 3.8 | 122% | 3321 | 20.78x | 0.39 | 0.22 |",
        "| onnx | 224 | f32 | 160 | 76.6 |  | 181 | 1.13x | 2.80 | 2.80 |",
        "| matmul, outer product, B as K x N, 12x16 per invocation (the best) | 3.1 |",
        "| attention, flash (online softmax) | 2.9 (93% of the best matmul) |",
        "| native, host (2 threads) | 17.3 ms |",
        "| 224 | 5241.5 / 4658.6 ms (1.13x) | 6036.6 / 4922.8 ms (1.23x) | 0, 0, 50 |",
        "| 224 | 252.3 | 229.2 | 0.909x | 1.554x | 3.9 | 16.4 |",
    ] {
        assert!(tables.contains(row), "{row}\nnot in:\n{tables}");
    }
    assert_eq!(bench_tables(&copy, &["--check"]).0, 0);
    std::fs::remove_dir_all(&copy).unwrap();
}
