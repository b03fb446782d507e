//! The house: the layout shows the pipeline, and the tests keep it that way. No source file
//! imports a file that imports it back (directly or through others), `gpu/` imports nothing
//! above it, there is one lock policy, and the architecture map (the book's
//! docs/src/architecture.md) names every file.
//! Imports are read from the source text: `crate::a::b`, `super::x`, and a `mod.rs` naming
//! one of its own child modules (`child::Item`).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

fn src() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("src")
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The module path of a file: src/robot/sync.rs -> ["robot", "sync"], src/gpu/mod.rs ->
/// ["gpu"], src/lib.rs and src/main.rs -> [].
fn module_of(file: &Path) -> Vec<String> {
    let rel = file.strip_prefix(src()).unwrap().with_extension("");
    let mut m: Vec<String> = rel
        .iter()
        .map(|c| c.to_string_lossy().into_owned())
        .collect();
    if m.last().is_some_and(|l| l == "mod") {
        m.pop();
    }
    if m == ["lib"] || m == ["main"] {
        m.clear();
    }
    m
}

/// The source without comments (line comments and doc comments name modules in prose).
fn code(text: &str) -> String {
    text.lines()
        .map(|l| match l.find("//") {
            Some(i) if !l[..i].contains('"') => &l[..i],
            _ => l,
        })
        .collect::<Vec<_>>()
        .join("\n")
}

/// Every path `a::b::c` in `text` (not a tail of a longer one), as its segments.
fn paths(text: &str) -> Vec<Vec<String>> {
    let ident = |c: char| c.is_alphanumeric() || c == '_';
    let mut out = vec![];
    let chars: Vec<char> = text.chars().collect();
    let mut i = 0;
    while i < chars.len() {
        let starts = ident(chars[i]) && (i == 0 || !(ident(chars[i - 1]) || chars[i - 1] == ':'));
        if !starts {
            i += 1;
            continue;
        }
        let mut j = i;
        while j < chars.len() && (ident(chars[j]) || chars[j] == ':') {
            j += 1;
        }
        let word: String = chars[i..j].iter().collect();
        if word.contains("::") {
            out.push(
                word.split("::")
                    .filter(|s| !s.is_empty())
                    .map(String::from)
                    .collect(),
            );
        }
        i = j;
    }
    out
}

struct Tree {
    /// module path -> file
    modules: BTreeMap<Vec<String>, PathBuf>,
    /// file -> files it imports
    edges: BTreeMap<PathBuf, BTreeSet<PathBuf>>,
}

impl Tree {
    fn read() -> Tree {
        let mut files = vec![];
        rust_files(&src(), &mut files);
        // The binary's modules (main.rs, cli/) are a crate of their own above the library.
        files.retain(|f| {
            let r = f.strip_prefix(src()).unwrap();
            !(r.starts_with("cli") || r == Path::new("main.rs"))
        });
        let modules: BTreeMap<_, _> = files.iter().map(|f| (module_of(f), f.clone())).collect();
        let mut tree = Tree {
            modules,
            edges: BTreeMap::new(),
        };
        for f in &files {
            let text = code(&std::fs::read_to_string(f).unwrap());
            let me = module_of(f);
            let mut to = BTreeSet::new();
            for p in paths(&text) {
                let target = match p[0].as_str() {
                    "crate" => p[1..].to_vec(),
                    // super::super::x: each `super` climbs one module
                    "super" => {
                        let ups = p.iter().take_while(|s| *s == "super").count();
                        let base = &me[..me.len().saturating_sub(ups)];
                        [base, &p[ups..]].concat()
                    }
                    // a module naming its own children: `self::child`, `child::Item`
                    "self" => [&me[..], &p[1..]].concat(),
                    _ => [&me[..], &p[..]].concat(),
                };
                // (a path into nothing of the crate resolves to this file, dropped below)
                to.extend(tree.resolve(&target));
            }
            to.remove(f);
            tree.edges.insert(f.clone(), to);
        }
        tree
    }

    /// The file the longest module prefix of `path` lives in.
    fn resolve(&self, path: &[String]) -> Option<PathBuf> {
        (1..=path.len())
            .rev()
            .find_map(|n| self.modules.get(&path[..n]).cloned())
    }

    /// Strongly connected groups of more than one file (Tarjan).
    fn cycles(&self) -> Vec<Vec<PathBuf>> {
        struct State<'a> {
            tree: &'a Tree,
            index: BTreeMap<&'a PathBuf, usize>,
            low: BTreeMap<&'a PathBuf, usize>,
            stack: Vec<&'a PathBuf>,
            on: BTreeSet<&'a PathBuf>,
            out: Vec<Vec<PathBuf>>,
        }
        fn visit<'a>(s: &mut State<'a>, v: &'a PathBuf) {
            let n = s.index.len();
            s.index.insert(v, n);
            s.low.insert(v, n);
            s.stack.push(v);
            s.on.insert(v);
            for w in &s.tree.edges[v] {
                if !s.index.contains_key(w) {
                    visit(s, w);
                    let lw = s.low[w];
                    let lv = s.low.get_mut(v).unwrap();
                    *lv = (*lv).min(lw);
                } else if s.on.contains(w) {
                    let iw = s.index[w];
                    let lv = s.low.get_mut(v).unwrap();
                    *lv = (*lv).min(iw);
                }
            }
            if s.low[v] == s.index[v] {
                let mut group = vec![];
                loop {
                    let w = s.stack.pop().unwrap();
                    s.on.remove(w);
                    group.push(w.clone());
                    if w == v {
                        break;
                    }
                }
                if group.len() > 1 {
                    s.out.push(group);
                }
            }
        }
        let mut s = State {
            tree: self,
            index: BTreeMap::new(),
            low: BTreeMap::new(),
            stack: vec![],
            on: BTreeSet::new(),
            out: vec![],
        };
        for f in self.edges.keys() {
            if !s.index.contains_key(f) {
                visit(&mut s, f);
            }
        }
        s.out
    }
}

fn rel(p: &Path) -> String {
    p.strip_prefix(src()).unwrap().display().to_string()
}

#[test]
fn no_file_imports_a_file_that_imports_it_back() {
    let tree = Tree::read();
    let cycles: Vec<String> = tree
        .cycles()
        .iter()
        .map(|g| {
            let mut names: Vec<String> = g.iter().map(|f| rel(f)).collect();
            names.sort();
            names.join(" <-> ")
        })
        .collect();
    assert!(cycles.is_empty(), "import circles:\n{}", cycles.join("\n"));
}

#[test]
fn the_checker_sees_a_circle_when_there_is_one() {
    // The reader itself: robot/source.rs imports robot/pipeline.rs; were pipeline.rs to
    // import source.rs back, that pair would be a circle. Check the edge is seen, and that
    // a synthetic back edge makes `cycles` report the pair.
    let mut tree = Tree::read();
    let (source, pipeline) = (
        src().join("robot/source.rs"),
        src().join("robot/pipeline.rs"),
    );
    assert!(
        tree.edges[&source].contains(&pipeline),
        "{:?}",
        tree.edges[&source]
    );
    tree.edges
        .get_mut(&pipeline)
        .unwrap()
        .insert(source.clone());
    let found = tree.cycles();
    assert!(
        found
            .iter()
            .any(|g| g.contains(&source) && g.contains(&pipeline)),
        "{found:?}"
    );
    // mod.rs naming a child counts: gpu/mod.rs re-exports device.rs.
    assert!(tree.edges[&src().join("gpu/mod.rs")].contains(&src().join("gpu/device.rs")));
}

#[test]
fn gpu_is_the_ground_floor() {
    let tree = Tree::read();
    // Besides itself, the GPU floor may use only the error type and atomic writes.
    let allowed = [src().join("error.rs"), src().join("io.rs")];
    let mut above = vec![];
    for (f, to) in &tree.edges {
        if !rel(f).starts_with("gpu/") {
            continue;
        }
        for t in to {
            if !rel(t).starts_with("gpu/") && !allowed.contains(t) {
                above.push(format!("{} -> {}", rel(f), rel(t)));
            }
        }
    }
    assert!(
        above.is_empty(),
        "gpu/ imports from above it:\n{}",
        above.join("\n")
    );
}

#[test]
fn one_lock_policy() {
    // Every lock goes through `gpu::hold` (a panicked frame does not poison the engine for
    // a node's next frames); `lock().unwrap()` would make one panic everyone's.
    let mut files = vec![];
    rust_files(&src(), &mut files);
    let mut bad = vec![];
    for f in files {
        for (i, l) in code(&std::fs::read_to_string(&f).unwrap())
            .lines()
            .enumerate()
        {
            if l.contains(".lock().unwrap()") || l.contains(".lock().expect(") {
                bad.push(format!("{}:{}", rel(&f), i + 1));
            }
        }
    }
    assert!(bad.is_empty(), "locks outside `hold`: {}", bad.join(", "));
}

#[test]
fn the_library_never_prints_nor_owns_the_process() {
    // The binary (main.rs, cli/) prints and exits; the library logs through `log` and
    // returns errors, so an embedder's process is its own.
    let mut files = vec![];
    rust_files(&src(), &mut files);
    let mut bad = vec![];
    for f in files {
        let r = rel(&f);
        if r == "main.rs" || r.starts_with("cli/") {
            continue;
        }
        for (i, l) in code(&std::fs::read_to_string(&f).unwrap())
            .lines()
            .enumerate()
        {
            for what in [
                "println!",
                "eprintln!",
                "print!(",
                "eprint!(",
                "process::exit",
                "libc::signal",
            ] {
                if l.contains(what) {
                    bad.push(format!("{r}:{}: {what}", i + 1));
                }
            }
        }
    }
    assert!(
        bad.is_empty(),
        "the library prints or owns the process: {}",
        bad.join(", ")
    );
}

#[test]
fn the_architecture_map_names_every_source_file() {
    // The map is the book's architecture chapter's block that opens with `src/`.
    let chapter = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/src/architecture.md"),
    )
    .unwrap();
    let start = chapter
        .find("```text\nsrc/\n")
        .expect("docs/src/architecture.md: a ```text block opening with src/ (the map)")
        + "```text\n".len();
    let map = &chapter[start..start + chapter[start..].find("\n```").expect("the map's end")];
    let mut files = vec![];
    rust_files(&src(), &mut files);
    let mut missing = vec![];
    for f in &files {
        let name = f.file_name().unwrap().to_string_lossy().into_owned();
        if ["mod.rs", "lib.rs"].contains(&name.as_str()) {
            continue;
        }
        let dir = f.parent().unwrap();
        let named_dir =
            |d: &Path| map.contains(&format!("{}/", d.file_name().unwrap().to_string_lossy()));
        // a file is named as `name.rs`; its folder must be named too
        if !map.contains(&name) || (dir != src() && !named_dir(dir)) {
            missing.push(rel(f));
        }
    }
    assert!(
        missing.is_empty(),
        "the architecture map (docs/src/architecture.md) does not name: {}",
        missing.join(", ")
    );
    // and names nothing that is gone (in its src/ part; tests/ names test files)
    let src_part = &map[..map.find("\nshaders/").unwrap_or(map.len())];
    for word in src_part.split_whitespace() {
        let w = word.trim_matches(|c: char| !(c.is_alphanumeric() || c == '_' || c == '.'));
        if w.ends_with(".rs") && !files.iter().any(|f| f.file_name().is_some_and(|n| n == w)) {
            panic!(
                "the architecture map (docs/src/architecture.md) names {w}, which is not in src/"
            );
        }
    }
}
