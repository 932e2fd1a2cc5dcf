//! Kernel parameters as typed uniform blocks. Each kernel's `Params` is declared once in Rust,
//! with the [`uniform!`](crate::uniform) macro, field for field as the WGSL struct of the same
//! name: `#[repr(C)]`, `Pod`, and a list of its fields' names, offsets and types, which
//! [`check_wgsl`] compares with the WGSL struct as naga reads it (tests/shaders.rs runs it for
//! every typed kernel), so a field added, dropped, moved or retyped on one side fails a test
//! instead of shifting every later parameter.

/// A kernel's uniform block: what [`uniform!`](crate::uniform) declares.
pub trait Uniform: bytemuck::Pod {
    /// Name, byte offset and Rust type of each field, in order.
    const FIELDS: &'static [(&'static str, usize, &'static str)];

    /// The bytes to bind.
    fn bytes(&self) -> Vec<u8> {
        bytemuck::bytes_of(self).to_vec()
    }
}

/// Declares a uniform struct: `#[repr(C)]`, zeroable, `Pod` (every field a 4-byte scalar), and
/// its [`Uniform::FIELDS`].
#[macro_export]
macro_rules! uniform {
    ($(#[$m:meta])* pub struct $name:ident { $($(#[$fm:meta])* pub $field:ident : $ty:ty),* $(,)? }) => {
        $(#[$m])*
        #[repr(C)]
        #[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
        pub struct $name { $($(#[$fm])* pub $field: $ty),* }
        impl $crate::ops::uniform::Uniform for $name {
            const FIELDS: &'static [(&'static str, usize, &'static str)] =
                &[$((stringify!($field), std::mem::offset_of!($name, $field), stringify!($ty))),*];
        }
    };
}

/// Checks `U` against the WGSL struct `name` of `src`: the same fields in the same order at
/// the same offsets with the same scalar types, and the same size (a multiple of 16 bytes, as a
/// uniform binding needs).
pub fn check_wgsl<U: Uniform>(src: &str, name: &str) -> Result<(), String> {
    let module = naga::front::wgsl::parse_str(src).map_err(|e| e.emit_to_string(src))?;
    let (members, span) = module
        .types
        .iter()
        .find_map(|(_, t)| match (&t.name, &t.inner) {
            (Some(n), naga::TypeInner::Struct { members, span }) if n == name => {
                Some((members, *span))
            }
            _ => None,
        })
        .ok_or_else(|| format!("the source declares no struct {name}"))?;
    let wgsl: Vec<(String, usize, String)> = members
        .iter()
        .map(|m| {
            let ty = match &module.types[m.ty].inner {
                naga::TypeInner::Scalar(s) => match (s.kind, s.width) {
                    (naga::ScalarKind::Uint, 4) => "u32",
                    (naga::ScalarKind::Sint, 4) => "i32",
                    (naga::ScalarKind::Float, 4) => "f32",
                    _ => "other scalar",
                },
                _ => "not a scalar",
            };
            (
                m.name.clone().unwrap_or_default(),
                m.offset as usize,
                ty.to_string(),
            )
        })
        .collect();
    let rust: Vec<(String, usize, String)> = U::FIELDS
        .iter()
        .map(|(n, o, t)| (n.to_string(), *o, t.to_string()))
        .collect();
    if wgsl != rust {
        let show = |v: &[(String, usize, String)]| {
            v.iter()
                .map(|(n, o, t)| format!("{n}: {t} @{o}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        return Err(format!(
            "WGSL {name} [{}] against Rust [{}]",
            show(&wgsl),
            show(&rust)
        ));
    }
    let size = std::mem::size_of::<U>();
    if span as usize != size || !size.is_multiple_of(16) {
        return Err(format!(
            "WGSL {name} is {span} bytes, Rust {size} (a multiple of 16 needed)"
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::check_wgsl;

    crate::uniform! {
        pub struct Two {
            pub a: u32,
            pub b: f32,
            pub c: i32,
            pub d: u32,
        }
    }

    #[test]
    fn a_struct_is_checked_field_for_field() {
        let ok = "struct Params { a: u32, b: f32, c: i32, d: u32 }\n@group(0) @binding(0) var<uniform> p: Params;";
        check_wgsl::<Two>(ok, "Params").unwrap();
        for (bad, why) in [
            (
                "struct Params { a: u32, c: i32, b: f32, d: u32 }",
                "WGSL Params",
            ),
            (
                "struct Params { a: u32, b: u32, c: i32, d: u32 }",
                "WGSL Params",
            ),
            (
                "struct Params { a: u32, b: f32, c: i32, d: u32, e: u32 }",
                "WGSL Params",
            ),
            ("struct Other { a: u32 }", "no struct Params"),
        ] {
            let e = check_wgsl::<Two>(bad, "Params").unwrap_err();
            assert!(e.contains(why), "{bad}: {e}");
        }
    }
}
