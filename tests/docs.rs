//! The README documents every environment variable the crate reads.

use std::path::Path;

/// Every `"MOTO_…"` string literal in the Rust files under `dir`.
fn env_names(dir: &Path, out: &mut Vec<String>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            env_names(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            let text = std::fs::read_to_string(&path).unwrap();
            for (at, _) in text.match_indices("\"MOTO_") {
                let name: String = text[at + 1..]
                    .chars()
                    .take_while(|c| c.is_ascii_uppercase() || c.is_ascii_digit() || *c == '_')
                    .collect();
                out.push(name);
            }
        }
    }
}

#[test]
fn the_readme_names_every_environment_variable_the_crate_reads() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut names = Vec::new();
    env_names(&root.join("src"), &mut names);
    env_names(&root.join("benches"), &mut names);
    names.sort();
    names.dedup();
    assert!(
        names.len() >= 20 && names.iter().any(|n| n == "MOTO_ADAPTER"),
        "found only {names:?}"
    );
    let readme = std::fs::read_to_string(root.join("README.md")).unwrap();
    let missing: Vec<_> = names
        .iter()
        .filter(|n| !readme.contains(&format!("`{n}")))
        .collect();
    assert!(missing.is_empty(), "README.md does not name {missing:?}");
}
