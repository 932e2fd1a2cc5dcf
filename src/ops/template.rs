//! Kernel sources generated from WGSL templates. A template marks each place the host fills
//! with `/*@NAME*/` (inline) or `//@NAME` (a line of its own); [`fill`] replaces every marker
//! with its part and fails, naming the template, where a marker is missing, appears twice or is
//! left unfilled. Nothing else edits shader text, so the WGSL that runs is the template with its
//! parts, and a test that renders every kernel the plans can choose checks every marker
//! (tests/shaders.rs, `moto kernels --dump`).

use crate::error::{Error, Result};

/// A marker found in a template: its byte range and name.
struct Marker<'a> {
    start: usize,
    end: usize,
    name: &'a str,
}

fn is_name(c: char) -> bool {
    c.is_ascii_uppercase() || c.is_ascii_digit() || c == '_'
}

/// Every marker of `text`, in order.
fn markers(text: &str) -> Vec<Marker<'_>> {
    let mut out = Vec::new();
    let mut at = 0;
    while let Some(i) = text[at..].find("@").map(|i| at + i) {
        at = i + 1;
        let name_len = text[at..]
            .find(|c: char| !is_name(c))
            .unwrap_or(text.len() - at);
        if name_len == 0 {
            continue;
        }
        let name = &text[at..at + name_len];
        let after = at + name_len;
        if i >= 2 && &text[i - 2..i] == "/*" && text[after..].starts_with("*/") {
            out.push(Marker {
                start: i - 2,
                end: after + 2,
                name,
            });
        } else if i >= 2 && &text[i - 2..i] == "//" {
            out.push(Marker {
                start: i - 2,
                end: after,
                name,
            });
        }
        at = after;
    }
    out
}

/// `text` (the template `template`) with each marker replaced by its part in `parts`.
pub fn fill(template: &str, text: &str, parts: &[(&str, &str)]) -> Result<String> {
    let found = markers(text);
    let bad = |what: String| Error::Gpu(format!("kernel template {template}: {what}"));
    for (i, m) in found.iter().enumerate() {
        if found[..i].iter().any(|o| o.name == m.name) {
            return Err(bad(format!("marker @{} appears twice", m.name)));
        }
        if !parts.iter().any(|(n, _)| *n == m.name) {
            return Err(bad(format!("marker @{} is not filled", m.name)));
        }
    }
    for (i, (name, _)) in parts.iter().enumerate() {
        if parts[..i].iter().any(|(n, _)| n == name) {
            return Err(bad(format!("part {name} is given twice")));
        }
        if !found.iter().any(|m| m.name == *name) {
            return Err(bad(format!("it has no marker @{name}")));
        }
    }
    let mut out =
        String::with_capacity(text.len() + parts.iter().map(|(_, p)| p.len()).sum::<usize>());
    let mut at = 0;
    for m in &found {
        out.push_str(&text[at..m.start]);
        out.push_str(
            parts
                .iter()
                .find(|(n, _)| *n == m.name)
                .map_or("", |(_, p)| p),
        );
        at = m.end;
    }
    out.push_str(&text[at..]);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::fill;

    #[test]
    fn every_marker_is_filled_once() {
        let t = "const TM: u32 = /*@TM*/;\nfn f() {\n    //@BODY\n}\n// a comment @ x, @lower\n";
        assert_eq!(
            fill("t", t, &[("TM", "8u"), ("BODY", "let a = 1;")]).unwrap(),
            "const TM: u32 = 8u;\nfn f() {\n    let a = 1;\n}\n// a comment @ x, @lower\n"
        );
        for (parts, why) in [
            (&[("TM", "8u")][..], "@BODY is not filled"),
            (
                &[("TM", "8u"), ("BODY", ""), ("ROWS", "")][..],
                "no marker @ROWS",
            ),
            (
                &[("TM", "8u"), ("TM", "4u"), ("BODY", "")][..],
                "given twice",
            ),
        ] {
            let e = fill("t", t, parts).unwrap_err().to_string();
            assert!(e.contains(why) && e.contains("template t"), "{e}");
        }
        let twice = "/*@A*/ //@A\n";
        assert!(fill("t", twice, &[("A", "")])
            .unwrap_err()
            .to_string()
            .contains("twice"));
    }
}
