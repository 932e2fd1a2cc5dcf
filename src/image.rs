//! Frames in and out: image files (PNG/JPEG) and video files (through an `ffmpeg` on PATH) to
//! RGB8, model preprocessing, and the official visualisation back to uint8, PNG and GIF.

use crate::config::Preprocess;
use crate::error::{Error, Result};
use std::path::{Path, PathBuf};

/// An RGB8 image, rows top to bottom, HWC.
#[derive(Clone, Debug, PartialEq)]
pub struct RgbImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

/// The largest image side read from a file, in pixels: the size is read from the header and
/// refused before any pixel is decoded (a small compressed file can claim a huge size).
pub const MAX_IMAGE_SIDE: u32 = 8192;
/// The most memory one decode may allocate.
const MAX_DECODE_BYTES: u64 = 512 << 20;

impl RgbImage {
    pub fn load(path: &Path) -> Result<RgbImage> {
        let cannot = |e: image::ImageError| Error::file(path, format!("cannot read image: {e}"));
        let reader = || -> Result<_> {
            image::ImageReader::open(path)
                .map_err(|e| Error::Io {
                    path: path.into(),
                    source: e,
                })?
                .with_guessed_format()
                .map_err(|e| Error::Io {
                    path: path.into(),
                    source: e,
                })
        };
        let (w, h) = reader()?.into_dimensions().map_err(cannot)?;
        if w > MAX_IMAGE_SIDE || h > MAX_IMAGE_SIDE {
            return Err(Error::file(
                path,
                format!("image is {w}x{h} pixels, over the limit of {MAX_IMAGE_SIDE} per side"),
            ));
        }
        let mut limits = image::Limits::default();
        limits.max_image_width = Some(MAX_IMAGE_SIDE);
        limits.max_image_height = Some(MAX_IMAGE_SIDE);
        limits.max_alloc = Some(MAX_DECODE_BYTES);
        let mut r = reader()?;
        r.limits(limits);
        let img = r.decode().map_err(cannot)?;
        let rgb = img.to_rgb8();
        Ok(RgbImage {
            width: rgb.width() as usize,
            height: rgb.height() as usize,
            data: rgb.into_raw(),
        })
    }

    /// Model input (3, size, size): /255, antialiased bicubic resize, (x − mean)/std.
    pub fn preprocess(&self, p: &Preprocess) -> Result<Vec<f32>> {
        crate::ops::resize::preprocess_rgb8(
            &self.data,
            self.width,
            self.height,
            p.size,
            p.mean,
            p.std,
        )
    }

    pub fn save_png(&self, path: &Path) -> Result<()> {
        image::save_buffer(
            path,
            &self.data,
            self.width as u32,
            self.height as u32,
            image::ColorType::Rgb8,
        )
        .map_err(|e| Error::file(path, format!("cannot write PNG: {e}")))
    }
}

/// Normalized (3, S, S) → RGB8 as the official visualisation does: x·std + mean, clamp to
/// [0, 1], ×255 truncated.
pub fn to_rgb8(x: &[f32], p: &Preprocess) -> Result<RgbImage> {
    let s = p.size;
    if x.len() != 3 * s * s {
        return Err(Error::shape(format!(
            "image of {} values is not 3x{s}x{s}",
            x.len()
        )));
    }
    let mut data = vec![0u8; 3 * s * s];
    for c in 0..3 {
        for i in 0..s * s {
            let v = (x[c * s * s + i] * p.std[c] + p.mean[c]).clamp(0.0, 1.0);
            data[i * 3 + c] = (v * 255.0) as u8;
        }
    }
    Ok(RgbImage {
        width: s,
        height: s,
        data,
    })
}

/// Frames side by side (same heights), for comparison strips.
pub fn hstack(frames: &[RgbImage]) -> Result<RgbImage> {
    let h = frames
        .first()
        .map(|f| f.height)
        .ok_or_else(|| Error::input("no frames to stack"))?;
    if frames.iter().any(|f| f.height != h) {
        return Err(Error::input("frames to stack differ in height"));
    }
    let w: usize = frames.iter().map(|f| f.width).sum();
    let mut data = vec![0u8; w * h * 3];
    let mut x0 = 0;
    for f in frames {
        for y in 0..h {
            data[(y * w + x0) * 3..(y * w + x0 + f.width) * 3]
                .copy_from_slice(&f.data[y * f.width * 3..(y + 1) * f.width * 3]);
        }
        x0 += f.width;
    }
    Ok(RgbImage {
        width: w,
        height: h,
        data,
    })
}

/// Frames stacked top to bottom (same widths).
pub fn vstack(rows: &[RgbImage]) -> Result<RgbImage> {
    let w = rows
        .first()
        .map(|f| f.width)
        .ok_or_else(|| Error::input("no rows to stack"))?;
    if rows.iter().any(|f| f.width != w) {
        return Err(Error::input("rows to stack differ in width"));
    }
    Ok(RgbImage {
        width: w,
        height: rows.iter().map(|r| r.height).sum(),
        data: rows.iter().flat_map(|r| r.data.iter().copied()).collect(),
    })
}

/// Writes an animated GIF (looping), `delay_ms` per frame.
pub fn save_gif(path: &Path, frames: &[RgbImage], delay_ms: u32) -> Result<()> {
    use image::codecs::gif::{GifEncoder, Repeat};
    let file = std::fs::File::create(path).map_err(|e| Error::Io {
        path: path.into(),
        source: e,
    })?;
    let mut enc = GifEncoder::new_with_speed(file, 10);
    enc.set_repeat(Repeat::Infinite)
        .map_err(|e| Error::file(path, e.to_string()))?;
    for f in frames {
        let rgba: Vec<u8> = f
            .data
            .chunks_exact(3)
            .flat_map(|p| [p[0], p[1], p[2], 255])
            .collect();
        let buf = image::RgbaImage::from_raw(f.width as u32, f.height as u32, rgba)
            .ok_or_else(|| Error::input("bad frame buffer"))?;
        let frame =
            image::Frame::from_parts(buf, 0, 0, image::Delay::from_numer_denom_ms(delay_ms, 1));
        enc.encode_frame(frame)
            .map_err(|e| Error::file(path, format!("cannot write GIF: {e}")))?;
    }
    Ok(())
}

const VIDEO_EXT: &[&str] = &["mp4", "avi", "mov", "mkv", "webm", "m4v"];
const IMAGE_EXT: &[&str] = &["png", "jpg", "jpeg", "bmp", "gif", "webp"];

fn has_ext(p: &Path, exts: &[&str]) -> bool {
    p.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| exts.contains(&e.to_ascii_lowercase().as_str()))
}

/// A frame read from the inputs, with the name outputs give it: the image file's path, or
/// `VIDEO#N` for frame N (from 0) of a video.
#[derive(Clone, Debug, PartialEq)]
pub struct Named {
    pub name: String,
    pub image: RgbImage,
}

/// Size and declared frame count (when the container has one) of a video's first stream.
fn probe(path: &Path) -> Result<(usize, usize, Option<usize>)> {
    let out = std::process::Command::new("ffprobe")
        .args(["-v", "error", "-select_streams", "v:0", "-show_entries", "stream=width,height,nb_frames", "-of", "csv=p=0"])
        .arg(path)
        .output()
        .map_err(|_| Error::file(path, "reading video needs `ffmpeg` and `ffprobe` on PATH (or extract the frames to PNG files and pass those)"))?;
    let text = String::from_utf8_lossy(&out.stdout);
    let fields: Vec<&str> = text
        .lines()
        .next()
        .unwrap_or("")
        .split(',')
        .map(str::trim)
        .collect();
    match (out.status.success(), fields.as_slice()) {
        (true, [w, h, n, ..]) => match (w.parse::<usize>(), h.parse::<usize>()) {
            (Ok(w), Ok(h)) if w > 0 && h > 0 => Ok((w, h, n.parse().ok())),
            _ => Err(Error::file(
                path,
                "ffprobe found no video stream of a known size",
            )),
        },
        _ => Err(Error::file(
            path,
            format!(
                "ffprobe cannot read this video: {}",
                String::from_utf8_lossy(&out.stderr)
                    .lines()
                    .next()
                    .unwrap_or("no video stream")
            ),
        )),
    }
}

/// Decodes a video's frames in order through an `ffmpeg` pipe (raw RGB, no temporary files),
/// handing each to `each`. A video ffmpeg decodes only in part (it reports errors, or gives
/// fewer frames than the container declares, even when it exits 0) is an error.
pub fn read_video(
    path: &Path,
    mut each: impl FnMut(usize, RgbImage) -> Result<()>,
) -> Result<usize> {
    use std::io::Read;
    let (w, h, declared) = probe(path)?;
    if w > MAX_IMAGE_SIDE as usize || h > MAX_IMAGE_SIDE as usize {
        return Err(Error::file(
            path,
            format!("video frames are {w}x{h} pixels, over the limit of {MAX_IMAGE_SIDE} per side"),
        ));
    }
    let mut child = std::process::Command::new("ffmpeg")
        .args(["-v", "error", "-nostdin", "-i"])
        .arg(path)
        .args(["-map", "0:v:0", "-fps_mode", "passthrough", "-f", "rawvideo", "-pix_fmt", "rgb24", "-"])
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .map_err(|_| Error::file(path, "reading video needs an `ffmpeg` executable on PATH (or extract the frames to PNG files and pass those)"))?;
    // Read stderr beside stdout, so that a chatty decoder cannot fill its pipe and stall.
    let mut stderr = child.stderr.take().expect("piped stderr");
    let errors = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = stderr.read_to_string(&mut s);
        s
    });
    let mut stdout = child.stdout.take().expect("piped stdout");
    let mut n = 0;
    let result = (|| -> Result<()> {
        loop {
            let mut data = vec![0u8; w * h * 3];
            let mut got = 0;
            while got < data.len() {
                match stdout.read(&mut data[got..]) {
                    Ok(0) => break,
                    Ok(k) => got += k,
                    Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                    Err(e) => {
                        return Err(Error::Io {
                            path: path.into(),
                            source: e,
                        })
                    }
                }
            }
            match got {
                0 => return Ok(()),
                g if g < data.len() => {
                    return Err(Error::file(path, "ffmpeg stopped in the middle of a frame"))
                }
                _ => {}
            }
            each(
                n,
                RgbImage {
                    width: w,
                    height: h,
                    data,
                },
            )?;
            n += 1;
        }
    })();
    drop(stdout);
    let status = child.wait().map_err(|e| Error::Io {
        path: path.into(),
        source: e,
    })?;
    let errors = errors.join().unwrap_or_default();
    result?;
    if !status.success() || !errors.trim().is_empty() {
        let first = errors
            .lines()
            .find(|l| !l.trim().is_empty())
            .unwrap_or("no message");
        return Err(Error::file(
            path,
            format!("ffmpeg could not decode this video whole (after {n} frames): {first}"),
        ));
    }
    if let Some(d) = declared.filter(|&d| n < d) {
        return Err(Error::file(
            path,
            format!("decoded {n} of the {d} frames the video declares: it is truncated or corrupt"),
        ));
    }
    if n == 0 {
        return Err(Error::file(path, "the video has no frames"));
    }
    Ok(n)
}

/// Reads CLI inputs as frames in order: image files as given, folders as their images sorted
/// by name, videos as their frames; of that whole sequence every `stride`-th frame is kept
/// (only kept image files are read). All kept frames must share one size.
pub fn read_inputs(inputs: &[PathBuf], stride: usize) -> Result<Vec<Named>> {
    if stride == 0 {
        return Err(Error::input("the stride must be at least 1"));
    }
    let mut out: Vec<Named> = Vec::new();
    let mut index = 0usize;
    let mut keep = |out: &mut Vec<Named>,
                    name: &dyn Fn() -> String,
                    image: &mut dyn FnMut() -> Result<RgbImage>|
     -> Result<()> {
        if index.is_multiple_of(stride) {
            let image = image()?;
            if let Some(first) = out.first() {
                if (image.width, image.height) != (first.image.width, first.image.height) {
                    return Err(Error::input(format!(
                        "{}: frame is {}x{} but the first frame is {}x{}; all frames of one call must share a size",
                        name(),
                        image.width,
                        image.height,
                        first.image.width,
                        first.image.height
                    )));
                }
            }
            out.push(Named {
                name: name(),
                image,
            });
        }
        index += 1;
        Ok(())
    };
    for p in inputs {
        if p.is_dir() {
            let mut v: Vec<PathBuf> = std::fs::read_dir(p)
                .map_err(|e| Error::Io {
                    path: p.clone(),
                    source: e,
                })?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| has_ext(f, IMAGE_EXT))
                .collect();
            v.sort();
            if v.is_empty() {
                return Err(Error::file(p, "no image files in this folder"));
            }
            for f in v {
                keep(&mut out, &|| f.display().to_string(), &mut || {
                    RgbImage::load(&f)
                })?;
            }
        } else if !p.exists() {
            return Err(Error::file(p, "no such file"));
        } else if has_ext(p, VIDEO_EXT) {
            read_video(p, |k, img| {
                let mut img = Some(img);
                keep(&mut out, &|| format!("{}#{k}", p.display()), &mut || {
                    Ok(img.take().expect("one frame"))
                })
            })?;
        } else {
            keep(&mut out, &|| p.display().to_string(), &mut || {
                RgbImage::load(p)
            })?;
        }
    }
    Ok(out)
}
