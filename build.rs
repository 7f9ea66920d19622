//! Records the commit the `opesel` binary is built from, as `OPESEL_BUILD_COMMIT`, so the files
//! of `opesel experiment main` say which source made them (a run's working directory may be a
//! checkout of another commit). Absent when the source is not a git checkout; uncommitted
//! changes are not recorded.

use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    let Some(commit) = git(&["rev-parse", "HEAD"]) else {
        return;
    };
    println!("cargo:rustc-env=OPESEL_BUILD_COMMIT={commit}");
    // Built again when HEAD moves: HEAD itself and the branch file it names, if any.
    let branch = git(&["rev-parse", "--symbolic-full-name", "HEAD"])
        .filter(|r| r.starts_with("refs/"))
        .and_then(|r| git(&["rev-parse", "--git-path", &r]));
    let head = git(&["rev-parse", "--git-path", "HEAD"]);
    for path in [head, branch].into_iter().flatten() {
        if std::path::Path::new(&path).exists() {
            println!("cargo:rerun-if-changed={path}");
        }
    }
}
