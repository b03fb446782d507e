//! Records the commit the module is built from (STEPP_COMMIT, for `stepp.__version__` and
//! `stepp --version`): the caller's STEPP_COMMIT (scripts/wheels sets it for builds where
//! git cannot see the checkout, as in the sid root), else git's HEAD, `-dirty` with local
//! changes to tracked files; nothing outside a git checkout (an unpacked sdist).

use std::path::Path;
use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git")
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn main() {
    println!("cargo:rerun-if-env-changed=STEPP_COMMIT");
    let given = std::env::var("STEPP_COMMIT").ok().filter(|c| !c.is_empty());
    let commit = given.or_else(|| {
        let head = git(&["rev-parse", "--short=12", "HEAD"])?;
        // measured again when HEAD moves (a commit, a checkout) or the index changes, and
        // when the sources do (an edit that makes the tree dirty)
        let watched = ["HEAD", "index", "packed-refs"]
            .into_iter()
            .map(String::from);
        let branch = git(&["symbolic-ref", "-q", "HEAD"]);
        for p in watched.chain(branch) {
            if let Some(path) = git(&["rev-parse", "--git-path", &p])
                && Path::new(env!("CARGO_MANIFEST_DIR")).join(&path).exists()
            {
                println!("cargo:rerun-if-changed={path}");
            }
        }
        for dir in [
            "../src",
            "../shaders",
            "src",
            "stepp",
            "../Cargo.toml",
            "Cargo.toml",
        ] {
            println!("cargo:rerun-if-changed={dir}");
        }
        let clean = git(&["status", "--porcelain", "--untracked-files=no"])?.is_empty();
        Some(if clean { head } else { format!("{head}-dirty") })
    });
    if let Some(c) = commit {
        println!("cargo:rustc-env=STEPP_COMMIT={c}");
    }
}
