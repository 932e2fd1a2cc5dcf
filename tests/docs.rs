//! Where environment variables may be read, and that the README documents those that are.

use std::path::{Path, PathBuf};

/// The Rust files under `dir`.
fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// Whether `path` is the command line (`src/main.rs`, `src/cli/`): the one place that maps
/// the environment into typed options.
fn is_cli(root: &Path, path: &Path) -> bool {
    let rel = path.strip_prefix(root).unwrap();
    rel == Path::new("src/main.rs") || rel.starts_with("src/cli")
}

#[test]
fn the_library_reads_and_sets_no_environment_variable() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut files = Vec::new();
    rust_files(&root.join("src"), &mut files);
    assert!(files.len() > 40, "found only {} files", files.len());
    let mut found = Vec::new();
    for f in files.iter().filter(|f| !is_cli(root, f)) {
        let text = std::fs::read_to_string(f).unwrap();
        for needle in [
            "env::var",
            "env::vars",
            "set_var(",
            "remove_var(",
            "env = \"",
        ] {
            if text.contains(needle) {
                found.push(format!(
                    "{}: {needle}",
                    f.strip_prefix(root).unwrap().display()
                ));
            }
        }
    }
    assert!(
        found.is_empty(),
        "environment read outside the CLI: {found:?}"
    );
}

#[test]
fn the_readme_names_every_environment_variable_the_cli_reads() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut files = Vec::new();
    rust_files(&root.join("src"), &mut files);
    let mut names = Vec::new();
    for f in files.iter().filter(|f| is_cli(root, f)) {
        let text = std::fs::read_to_string(f).unwrap();
        for (at, _) in text.match_indices("\"MOTO_") {
            let name: String = text[at + 1..]
                .chars()
                .take_while(|c| c.is_ascii_uppercase() || c.is_ascii_digit() || *c == '_')
                .collect();
            names.push(name);
        }
    }
    names.sort();
    names.dedup();
    assert!(
        names.iter().any(|n| n == "MOTO_ADAPTER"),
        "found only {names:?}"
    );
    // A handful a user needs; kernel A/Bs are `moto bench --force` flags.
    assert!(names.len() <= 6, "the CLI reads {names:?}");
    let readme = std::fs::read_to_string(root.join("README.md")).unwrap();
    let missing: Vec<_> = names
        .iter()
        .filter(|n| !readme.contains(&format!("`{n}")))
        .collect();
    assert!(missing.is_empty(), "README.md does not name {missing:?}");
}

#[test]
fn the_readme_stays_a_users_page() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let readme = std::fs::read_to_string(root.join("README.md")).unwrap();
    let lines = readme.lines().count();
    assert!(
        lines < 250,
        "README.md has {lines} lines; maintainers' detail goes in docs/"
    );
    // Its first lines give the two commands a newcomer needs.
    let head: String = readme.lines().take(6).collect::<Vec<_>>().join("\n");
    assert!(
        head.contains("cargo run --release -- demo") && head.contains("cargo test --release"),
        "{head}"
    );
    for doc in ["docs/ARCHITECTURE.md", "docs/KERNELS.md", "BENCHMARKS.md"] {
        assert!(root.join(doc).exists() && readme.contains(doc), "{doc}");
    }
}
