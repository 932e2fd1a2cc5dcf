//! One request of the openpi protocol, decoded with bounded cost before anything is known about
//! it: the message is read in place (no value tree), so a request costs its wire bytes plus the
//! one copy of its image, whatever it claims. A generic msgpack decoder builds a value per
//! element first, so a message of millions of nils cost tens of bytes per byte received.
//!
//! The top level must be a map. Its known keys are decoded (`observation/image` or `image`,
//! `prompt`, `reset`); any other key is skipped without allocating, since openpi clients send
//! whole observations (`observation/state`, `observation/wrist_image`, ...). A known key given
//! twice is an error, so no request decodes two images.

use crate::image::RgbImage;

/// What one request asks for.
#[derive(Debug, Default, PartialEq)]
pub struct Request {
    pub reset: bool,
    pub image: Option<RgbImage>,
    pub prompt: Option<String>,
}

/// The head of one msgpack value; strings and binaries borrow the message.
enum Head<'a> {
    Nil,
    Bool(bool),
    Uint(u64),
    /// Negative integers (their value is read back only by the tests).
    Int(#[cfg_attr(not(test), allow(dead_code))] i64),
    Float,
    Str(&'a [u8]),
    Bin(&'a [u8]),
    Ext,
    Array(u32),
    Map(u32),
}

struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

const TRUNCATED: &str = "request is not msgpack: truncated";

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.buf.len())
            .ok_or(TRUNCATED)?;
        let s = &self.buf[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    fn be(&mut self, n: usize) -> Result<u64, String> {
        Ok(self.take(n)?.iter().fold(0u64, |a, &b| (a << 8) | b as u64))
    }
    fn head(&mut self) -> Result<Head<'a>, String> {
        let m = self.take(1)?[0];
        Ok(match m {
            0x00..=0x7f => Head::Uint(m as u64),
            0x80..=0x8f => Head::Map((m & 0x0f) as u32),
            0x90..=0x9f => Head::Array((m & 0x0f) as u32),
            0xa0..=0xbf => Head::Str(self.take((m & 0x1f) as usize)?),
            0xc0 => Head::Nil,
            0xc1 => return Err("request is not msgpack: reserved byte 0xc1".into()),
            0xc2 => Head::Bool(false),
            0xc3 => Head::Bool(true),
            0xc4..=0xc6 => {
                let n = self.be(1 << (m - 0xc4))? as usize;
                Head::Bin(self.take(n)?)
            }
            0xc7..=0xc9 => {
                let n = self.be(1 << (m - 0xc7))? as usize;
                self.take(n.checked_add(1).ok_or(TRUNCATED)?)?;
                Head::Ext
            }
            0xca => {
                self.take(4)?;
                Head::Float
            }
            0xcb => {
                self.take(8)?;
                Head::Float
            }
            0xcc..=0xcf => Head::Uint(self.be(1 << (m - 0xcc))?),
            0xd0..=0xd3 => {
                let bytes = 1usize << (m - 0xd0);
                let v = self.be(bytes)?;
                let shift = 64 - 8 * bytes as u32;
                Head::Int(((v << shift) as i64) >> shift)
            }
            0xd4..=0xd8 => {
                self.take(1 + (1 << (m - 0xd4)))?;
                Head::Ext
            }
            0xd9..=0xdb => {
                let n = self.be(1 << (m - 0xd9))? as usize;
                Head::Str(self.take(n)?)
            }
            0xdc | 0xdd => Head::Array(self.be(if m == 0xdc { 2 } else { 4 })? as u32),
            0xde | 0xdf => Head::Map(self.be(if m == 0xde { 2 } else { 4 })? as u32),
            0xe0..=0xff => Head::Int(m as i8 as i64),
        })
    }
    /// Skips one value of any depth: a count of values still to skip, no recursion and no
    /// allocation; every value costs at least one byte, so time is bounded by the message.
    fn skip(&mut self) -> Result<(), String> {
        let mut pending: u64 = 1;
        while pending > 0 {
            pending -= 1;
            match self.head()? {
                Head::Array(n) => pending += n as u64,
                Head::Map(n) => pending += 2 * n as u64,
                _ => {}
            }
        }
        Ok(())
    }
    /// A map key: openpi packs ndarray keys as bytes, observation keys as strings.
    fn key(&mut self) -> Result<&'a [u8], String> {
        match self.head()? {
            Head::Str(s) | Head::Bin(s) => Ok(s),
            _ => Err("request has a map key that is not a string".into()),
        }
    }
}

fn text(s: &[u8], what: &str) -> Result<String, String> {
    std::str::from_utf8(s)
        .map(str::to_string)
        .map_err(|_| format!("`{what}` is not UTF-8"))
}

/// Decodes one request; `max_side` bounds the image's sides before its pixels are copied.
pub fn decode(msg: &[u8], max_side: usize) -> Result<Request, String> {
    let mut r = Reader { buf: msg, pos: 0 };
    let n = match r.head().map_err(|e| {
        if e == TRUNCATED {
            "request is not msgpack: empty or truncated".to_string()
        } else {
            e
        }
    })? {
        Head::Map(n) => n,
        _ => return Err("request is not a msgpack map".into()),
    };
    let mut req = Request::default();
    let (mut seen_image, mut seen_prompt, mut seen_reset) = (false, false, false);
    for _ in 0..n {
        let key = r.key()?;
        let once = |seen: &mut bool| {
            if std::mem::replace(seen, true) {
                Err(format!(
                    "request has `{}` twice",
                    String::from_utf8_lossy(key)
                ))
            } else {
                Ok(())
            }
        };
        match key {
            b"observation/image" | b"image" => {
                once(&mut seen_image)?;
                req.image = Some(ndarray_image(&mut r, max_side)?);
            }
            b"prompt" => {
                once(&mut seen_prompt)?;
                req.prompt = match r.head()? {
                    Head::Str(s) | Head::Bin(s) => Some(text(s, "prompt")?),
                    _ => return Err("`prompt` is not a string".into()),
                };
            }
            b"reset" => {
                once(&mut seen_reset)?;
                req.reset = match r.head()? {
                    Head::Bool(b) => b,
                    _ => return Err("`reset` is not a boolean".into()),
                };
            }
            _ => r.skip()?,
        }
    }
    if r.pos != msg.len() {
        return Err(format!(
            "request has {} bytes after its map",
            msg.len() - r.pos
        ));
    }
    Ok(req)
}

/// An openpi ndarray (`{__ndarray__: true, data, dtype, shape}`) of uint8 (H, W, 3): the shape
/// and the data's length are checked before the pixels are copied out of the message.
fn ndarray_image(r: &mut Reader, max_side: usize) -> Result<RgbImage, String> {
    let n = match r.head()? {
        Head::Map(n) => n,
        _ => return Err("`observation/image` is not an ndarray map".into()),
    };
    let (mut flag, mut data, mut dtype, mut shape) = (false, None, None, None);
    for _ in 0..n {
        match r.key()? {
            b"__ndarray__" => flag = matches!(r.head()?, Head::Bool(true)),
            b"data" => match r.head()? {
                Head::Bin(b) => data = Some(b),
                _ => return Err("ndarray data is not binary".into()),
            },
            b"dtype" => match r.head()? {
                Head::Str(s) | Head::Bin(s) => dtype = Some(text(s, "dtype")?),
                _ => return Err("ndarray dtype is not a string".into()),
            },
            b"shape" => {
                let dims = match r.head()? {
                    Head::Array(d) if d <= 8 => d,
                    Head::Array(d) => {
                        return Err(format!(
                            "`observation/image` has {d} dimensions, expected (H, W, 3)"
                        ))
                    }
                    _ => return Err("ndarray shape is not an array".into()),
                };
                let mut s = Vec::with_capacity(dims as usize);
                for _ in 0..dims {
                    match r.head()? {
                        Head::Uint(d) => s.push(d),
                        _ => return Err("bad shape entry (not a non-negative integer)".into()),
                    }
                }
                shape = Some(s);
            }
            _ => r.skip()?,
        }
    }
    if !flag {
        return Err("`observation/image` is not an ndarray (no __ndarray__ flag)".into());
    }
    let dtype = dtype.ok_or("ndarray without dtype")?;
    if !matches!(dtype.as_str(), "|u1" | "<u1" | "u1" | "uint8") {
        return Err(format!(
            "`observation/image` has dtype {dtype}, expected uint8 (|u1)"
        ));
    }
    let (h, w) = match shape.ok_or("ndarray without shape")?.as_slice() {
        &[h, w, 3] => (h, w),
        s => {
            return Err(format!(
                "`observation/image` has shape {s:?}, expected (H, W, 3)"
            ))
        }
    };
    if h == 0 || w == 0 || h > max_side as u64 || w > max_side as u64 {
        return Err(format!(
            "image {w}x{h} is outside 1..={max_side} pixels per side (--max-image-side)"
        ));
    }
    let (h, w) = (h as usize, w as usize);
    let data = data.ok_or("ndarray without binary data")?;
    if data.len() != h * w * 3 {
        return Err(format!(
            "image data has {} bytes, shape says {}",
            data.len(),
            h * w * 3
        ));
    }
    Ok(RgbImage {
        width: w,
        height: h,
        data: data.to_vec(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rmpv::Value;

    fn pack(v: &Value) -> Vec<u8> {
        let mut out = Vec::new();
        rmpv::encode::write_value(&mut out, v).unwrap();
        out
    }

    fn ndarray(data: Vec<u8>, shape: &[u64]) -> Value {
        Value::Map(vec![
            (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
            (Value::Binary(b"data".to_vec()), Value::Binary(data)),
            (Value::Binary(b"dtype".to_vec()), Value::from("|u1")),
            (
                Value::Binary(b"shape".to_vec()),
                Value::Array(shape.iter().map(|&d| Value::from(d)).collect()),
            ),
        ])
    }

    #[test]
    fn reads_an_openpi_observation_and_skips_what_it_does_not_use() {
        let img: Vec<u8> = (0..2 * 3 * 3).map(|i| i as u8).collect();
        let v = Value::Map(vec![
            (
                Value::from("observation/state"),
                Value::Array(vec![Value::F64(0.5), Value::from(-3), Value::Nil]),
            ),
            (
                Value::from("observation/wrist_image"),
                ndarray(vec![9; 12], &[2, 2, 3]),
            ),
            (
                Value::from("observation/image"),
                ndarray(img.clone(), &[2, 3, 3]),
            ),
            (
                Value::from("extra"),
                Value::Map(vec![
                    (Value::from("a"), Value::Ext(3, vec![1, 2])),
                    (Value::from(7), Value::F32(1.0)),
                ]),
            ),
            (Value::from("prompt"), Value::from("pick up the block")),
        ]);
        let r = decode(&pack(&v), 16).unwrap();
        assert_eq!(
            r.image,
            Some(RgbImage {
                width: 3,
                height: 2,
                data: img
            })
        );
        assert_eq!(r.prompt.as_deref(), Some("pick up the block"));
        assert!(!r.reset);
        let reset = decode(
            &pack(&Value::Map(vec![(
                Value::from("reset"),
                Value::Boolean(true),
            )])),
            16,
        )
        .unwrap();
        assert!(reset.reset && reset.image.is_none());
    }

    #[test]
    fn every_integer_width_and_sign_decodes() {
        for v in [
            0i64,
            1,
            127,
            128,
            255,
            256,
            65535,
            65536,
            1 << 40,
            -1,
            -32,
            -33,
            -128,
            -129,
            -32768,
            -32769,
            -(1 << 40),
            i64::MIN,
        ] {
            let bytes = pack(&Value::from(v));
            let mut r = Reader {
                buf: &bytes,
                pos: 0,
            };
            let got = match r.head().unwrap() {
                Head::Uint(u) => u as i128,
                Head::Int(i) => i as i128,
                _ => panic!("{v}: not an integer"),
            };
            assert_eq!(got, v as i128, "{bytes:02x?}");
            assert_eq!(r.pos, bytes.len());
        }
    }

    #[test]
    fn bad_requests_are_errors_that_say_why() {
        let img = ndarray(vec![0; 12], &[2, 2, 3]);
        let cases: Vec<(Vec<u8>, &str)> = vec![
            (vec![], "empty or truncated"),
            (vec![0xc1], "0xc1"),
            (pack(&Value::from(3)), "not a msgpack map"),
            (
                pack(&Value::Map(vec![
                    (Value::from("image"), img.clone()),
                    (Value::from("image"), img.clone()),
                ])),
                "twice",
            ),
            (
                pack(&Value::Map(vec![(Value::from("prompt"), Value::from(1))])),
                "not a string",
            ),
            (
                pack(&Value::Map(vec![(
                    Value::from("image"),
                    ndarray(vec![0; 12], &[2, 2]),
                )])),
                "shape",
            ),
            (
                pack(&Value::Map(vec![(
                    Value::from("image"),
                    ndarray(vec![0; 11], &[2, 2, 3]),
                )])),
                "bytes",
            ),
            (
                pack(&Value::Map(vec![(
                    Value::from("image"),
                    ndarray(vec![0; 3], &[17, 1, 3]),
                )])),
                "outside",
            ),
            (
                [pack(&Value::Map(vec![])), vec![0xc0]].concat(),
                "after its map",
            ),
            (vec![0xdf, 0xff, 0xff, 0xff, 0xff], "truncated"),
        ];
        for (bytes, needle) in cases {
            let e = decode(&bytes, 16).unwrap_err();
            assert!(
                e.contains(needle),
                "{bytes:02x?}: `{e}` should mention `{needle}`"
            );
        }
    }
}
