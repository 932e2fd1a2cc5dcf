//! `moto_wgpu._moto`: the engine in-process for Python. Frames come in as uint8 numpy arrays
//! (or paths, which go through the CLI's own readers), results go out as numpy arrays, and the
//! GIL is released while the GPU works. Every method calls the library function the matching
//! CLI command calls, so results are the CLI's bit for bit.

use moto::config::Preprocess;
use moto::image::{read_inputs, to_rgb8, RgbImage, MAX_IMAGE_SIDE};
use moto::models::moto_gpt::MotoGpt as Gpt;
use moto::models::tokenizer::LatentMotionTokenizer;
use moto::pipelines::generate::{self, Decoding};
use moto::pipelines::policy::{Policy as EnginePolicy, PolicyOptions};
use moto::{Error, Gpu, GpuOptions};
use numpy::ndarray::{Array1, Array2, Array3, Array4, ArrayViewD, Axis};
use numpy::{
    IntoPyArray, PyArray1, PyArray2, PyArray3, PyArray4, PyReadonlyArrayDyn, PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyFileNotFoundError, PyOSError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyTuple};
use std::path::PathBuf;
use std::sync::{Arc, Mutex, OnceLock};

/// The engine's error as the Python exception a caller expects.
fn py_err(e: Error) -> PyErr {
    let msg = e.to_string();
    match &e {
        Error::Io { source, .. } if source.kind() == std::io::ErrorKind::NotFound => {
            PyFileNotFoundError::new_err(msg)
        }
        Error::Io { .. } => PyOSError::new_err(msg),
        Error::File { path, .. } if !path.exists() => PyFileNotFoundError::new_err(msg),
        Error::Input(_) | Error::Shape(_) | Error::File { .. } => PyValueError::new_err(msg),
        _ => PyRuntimeError::new_err(msg),
    }
}

fn value_err(msg: impl Into<String>) -> PyErr {
    PyValueError::new_err(msg.into())
}

/// A GPU adapter opened once; models loaded on one device share it.
#[pyclass(frozen, module = "moto_wgpu")]
struct Device {
    gpu: Arc<Gpu>,
}

fn open(adapter: Option<String>) -> PyResult<Arc<Gpu>> {
    Gpu::new(&GpuOptions {
        adapter,
        ..Default::default()
    })
    .map_err(py_err)
}

/// The device models use when none is given: the best adapter, opened at the first load.
fn default_gpu(py: Python<'_>) -> PyResult<Arc<Gpu>> {
    static GPU: OnceLock<Mutex<Option<Arc<Gpu>>>> = OnceLock::new();
    let slot = GPU.get_or_init(|| Mutex::new(None));
    let mut g = slot.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(gpu) = g.as_ref() {
        return Ok(gpu.clone());
    }
    let gpu = py.detach(|| open(None))?;
    *g = Some(gpu.clone());
    Ok(gpu)
}

fn gpu_of(py: Python<'_>, device: Option<&Device>) -> PyResult<Arc<Gpu>> {
    match device {
        Some(d) => Ok(d.gpu.clone()),
        None => default_gpu(py),
    }
}

#[pymethods]
impl Device {
    /// Opens an adapter: `adapter` as the CLI's `--adapter` (`vulkan:llvmpipe`, `discrete`, a
    /// name substring); `None` picks the best one present.
    #[new]
    #[pyo3(signature = (adapter=None))]
    fn new(py: Python<'_>, adapter: Option<String>) -> PyResult<Self> {
        Ok(Device {
            gpu: py.detach(|| open(adapter))?,
        })
    }

    /// The adapter's name, backend and kernel choices.
    #[getter]
    fn name(&self) -> String {
        self.gpu.adapter_name()
    }

    fn __repr__(&self) -> String {
        format!("Device({:?})", self.gpu.adapter_name())
    }
}

/// One uint8 (H, W, 3) array as an image.
fn image_of(a: ArrayViewD<'_, u8>) -> PyResult<RgbImage> {
    let shape = a.shape();
    let [h, w, 3] = shape else {
        return Err(value_err(format!(
            "a frame must be a uint8 array of shape (H, W, 3), got shape {shape:?}"
        )));
    };
    if *h == 0 || *w == 0 || *h > MAX_IMAGE_SIDE as usize || *w > MAX_IMAGE_SIDE as usize {
        return Err(value_err(format!(
            "a frame of {w}x{h} pixels is outside 1..={MAX_IMAGE_SIDE} per side"
        )));
    }
    Ok(RgbImage {
        width: *w,
        height: *h,
        data: a.iter().copied().collect(),
    })
}

fn array_u8<'py>(obj: &Bound<'py, PyAny>) -> PyResult<Option<PyReadonlyArrayDyn<'py, u8>>> {
    if let Ok(a) = obj.extract::<PyReadonlyArrayDyn<'py, u8>>() {
        return Ok(Some(a));
    }
    if obj.hasattr("__array_interface__")? || obj.hasattr("dtype")? {
        let dtype = obj
            .getattr("dtype")
            .map(|d| d.to_string())
            .unwrap_or_default();
        return Err(value_err(format!(
            "frames must be uint8 arrays (H, W, 3), got dtype {dtype}"
        )));
    }
    Ok(None)
}

/// Every `stride`-th frame, read as the CLI reads them: of a uint8 (T, H, W, 3) array, a
/// sequence of (H, W, 3) arrays, or a path (image file, folder of frames, video) or a sequence
/// of paths.
fn frames_of(obj: &Bound<'_, PyAny>, stride: usize) -> PyResult<Vec<RgbImage>> {
    if stride == 0 {
        return Err(value_err("stride must be at least 1"));
    }
    if let Ok(p) = obj.extract::<PathBuf>() {
        return paths_frames(vec![p], stride);
    }
    if let Some(a) = array_u8(obj)? {
        let v = a.as_array();
        return match v.ndim() {
            4 => (0..v.shape()[0])
                .step_by(stride)
                .map(|t| image_of(v.index_axis(Axis(0), t)))
                .collect(),
            3 => Ok(vec![image_of(v)?]),
            _ => Err(value_err(format!(
                "frames must be a uint8 array of shape (T, H, W, 3), got shape {:?}",
                a.shape()
            ))),
        };
    }
    if obj.is_instance_of::<PyList>() || obj.is_instance_of::<PyTuple>() {
        let items: Vec<Bound<'_, PyAny>> = obj.try_iter()?.collect::<PyResult<_>>()?;
        if items.iter().all(|i| i.extract::<PathBuf>().is_ok()) {
            return paths_frames(
                items
                    .iter()
                    .map(|i| i.extract::<PathBuf>())
                    .collect::<PyResult<_>>()?,
                stride,
            );
        }
        let frames = items
            .iter()
            .step_by(stride)
            .map(|i| {
                array_u8(i)?
                    .ok_or_else(|| value_err("a frame must be a uint8 array (H, W, 3) or a path"))
                    .and_then(|a| image_of(a.as_array()))
            })
            .collect::<PyResult<Vec<_>>>()?;
        same_size(&frames)?;
        return Ok(frames);
    }
    Err(value_err(
        "frames must be a uint8 array (T, H, W, 3), a list of (H, W, 3) arrays, or paths",
    ))
}

fn paths_frames(paths: Vec<PathBuf>, stride: usize) -> PyResult<Vec<RgbImage>> {
    Ok(read_inputs(&paths, stride)
        .map_err(py_err)?
        .into_iter()
        .map(|f| f.image)
        .collect())
}

fn same_size(frames: &[RgbImage]) -> PyResult<()> {
    if let Some(f) = frames
        .iter()
        .find(|f| (f.width, f.height) != (frames[0].width, frames[0].height))
    {
        return Err(value_err(format!("a frame is {}x{} but the first frame is {}x{}; all frames of one call must share a size", f.width, f.height, frames[0].width, frames[0].height)));
    }
    Ok(())
}

/// One frame: a uint8 (H, W, 3) array or an image path.
fn frame_of(obj: &Bound<'_, PyAny>) -> PyResult<RgbImage> {
    if let Ok(p) = obj.extract::<PathBuf>() {
        return RgbImage::load(&p).map_err(py_err);
    }
    match array_u8(obj)? {
        Some(a) => image_of(a.as_array()),
        None => Err(value_err(
            "a frame must be a uint8 array (H, W, 3) or an image path",
        )),
    }
}

fn preprocess(frames: &[RgbImage], p: &Preprocess) -> PyResult<Vec<Vec<f32>>> {
    frames
        .iter()
        .map(|f| f.preprocess(p))
        .collect::<moto::Result<_>>()
        .map_err(py_err)
}

fn images<'py>(
    py: Python<'py>,
    frames: &[Vec<f32>],
    p: &Preprocess,
) -> PyResult<Bound<'py, PyArray4<u8>>> {
    let s = p.size;
    let mut data = Vec::with_capacity(frames.len() * s * s * 3);
    for f in frames {
        data.extend(to_rgb8(f, p).map_err(py_err)?.data);
    }
    Ok(Array4::from_shape_vec((frames.len(), s, s, 3), data)
        .map_err(|e| PyRuntimeError::new_err(e.to_string()))?
        .into_pyarray(py))
}

fn ids_array<'py, T: Copy + Into<i64>>(
    py: Python<'py>,
    rows: &[Vec<T>],
    width: usize,
) -> PyResult<Bound<'py, PyArray2<i64>>> {
    let data: Vec<i64> = rows.iter().flatten().map(|&v| v.into()).collect();
    Ok(Array2::from_shape_vec((rows.len(), width), data)
        .map_err(|e| PyRuntimeError::new_err(e.to_string()))?
        .into_pyarray(py))
}

fn floats2<'py>(
    py: Python<'py>,
    rows: &[Vec<f32>],
    width: usize,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    Ok(Array2::from_shape_vec((rows.len(), width), rows.concat())
        .map_err(|e| PyRuntimeError::new_err(e.to_string()))?
        .into_pyarray(py))
}

/// Ids as given by Python: a sequence of integers, each in the codebook.
fn ids_arg(ids: Vec<i64>, n: usize, codebook: usize) -> PyResult<Vec<u8>> {
    if ids.len() != n {
        return Err(value_err(format!(
            "decode needs {n} ids, got {}",
            ids.len()
        )));
    }
    ids.iter()
        .map(|&i| {
            if (0..codebook as i64).contains(&i) {
                Ok(i as u8)
            } else {
                Err(value_err(format!(
                    "id {i} is out of the codebook range 0..{}",
                    codebook - 1
                )))
            }
        })
        .collect()
}

/// The Latent Motion Tokenizer of a converted folder.
#[pyclass(frozen, module = "moto_wgpu")]
struct Tokenizer {
    model: LatentMotionTokenizer,
}

#[pymethods]
impl Tokenizer {
    /// Loads a converted tokenizer folder (`moto convert`).
    #[staticmethod]
    #[pyo3(signature = (path, device=None))]
    fn load(py: Python<'_>, path: PathBuf, device: Option<PyRef<'_, Device>>) -> PyResult<Self> {
        let gpu = gpu_of(py, device.as_deref())?;
        Ok(Tokenizer {
            model: py
                .detach(|| LatentMotionTokenizer::load(&gpu, &path))
                .map_err(py_err)?,
        })
    }

    /// Motion token ids, one row of `query_num` ids per consecutive pair of the kept frames
    /// (every `stride`-th), as int64 (pairs, query_num).
    #[pyo3(signature = (frames, stride=1))]
    fn tokenize<'py>(
        &self,
        py: Python<'py>,
        frames: &Bound<'py, PyAny>,
        stride: usize,
    ) -> PyResult<Bound<'py, PyArray2<i64>>> {
        let kept = frames_of(frames, stride)?;
        if kept.len() < 2 {
            return Err(value_err(format!(
                "tokenizing needs at least two frames, got {}",
                kept.len()
            )));
        }
        let m = &self.model;
        let ids = py.detach(|| {
            preprocess(&kept, &m.cfg.preprocess).and_then(|f| m.tokenize(&f).map_err(py_err))
        })?;
        ids_array(py, &ids, m.cfg.m_former.query_num)
    }

    /// The next frame predicted from `frame` and `query_num` motion token ids, uint8 (S, S, 3).
    fn decode<'py>(
        &self,
        py: Python<'py>,
        frame: &Bound<'py, PyAny>,
        ids: Vec<i64>,
    ) -> PyResult<Bound<'py, PyArray3<u8>>> {
        let m = &self.model;
        let ids = ids_arg(ids, m.cfg.decoder.query_num, m.cfg.codebook_size)?;
        let img = frame_of(frame)?;
        let next = py.detach(|| {
            let cond = img.preprocess(&m.cfg.preprocess).map_err(py_err)?;
            m.decode(std::slice::from_ref(&cond), std::slice::from_ref(&ids))
                .map_err(py_err)
        })?;
        let img = to_rgb8(&next[0], &m.cfg.preprocess).map_err(py_err)?;
        Ok(Array3::from_shape_vec((img.height, img.width, 3), img.data)
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))?
            .into_pyarray(py))
    }

    /// Video imitation: the demo's motion applied to `new_frame`, uint8 (T, S, S, 3) with the
    /// new frame first.
    fn imitate<'py>(
        &self,
        py: Python<'py>,
        demo_frames: &Bound<'py, PyAny>,
        new_frame: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray4<u8>>> {
        let m = &self.model;
        let (demo, first) = (frames_of(demo_frames, 1)?, frame_of(new_frame)?);
        let frames = py.detach(|| {
            let demo = preprocess(&demo, &m.cfg.preprocess)?;
            let first = first.preprocess(&m.cfg.preprocess).map_err(py_err)?;
            let (_, decoded) = moto::pipelines::imitate::imitate(m, &demo, &first, false, |_| {})
                .map_err(py_err)?;
            Ok::<_, PyErr>(std::iter::once(first).chain(decoded).collect::<Vec<_>>())
        })?;
        images(py, &frames, &m.cfg.preprocess)
    }

    /// The model's sizes and constants (its config.json `model` part) as a dict.
    #[getter]
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        json_to_py(
            py,
            &serde_json::to_value(&self.model.cfg)
                .map_err(|e| PyRuntimeError::new_err(e.to_string()))?,
        )
    }
}

/// What `generate` returns: the ids of every frame and the frames.
type Generated<'py> = (Bound<'py, PyArray2<i64>>, Bound<'py, PyArray4<u8>>);

/// A pre-trained Moto-GPT with the tokenizer that turns its ids into frames.
#[pyclass(frozen, name = "MotoGPT", module = "moto_wgpu")]
struct MotoGpt {
    gpt: Gpt,
    tok: LatentMotionTokenizer,
}

#[pymethods]
impl MotoGpt {
    /// Loads a converted Moto-GPT folder and a converted tokenizer folder on one device.
    #[staticmethod]
    #[pyo3(signature = (gpt_path, tokenizer_path, device=None))]
    fn load(
        py: Python<'_>,
        gpt_path: PathBuf,
        tokenizer_path: PathBuf,
        device: Option<PyRef<'_, Device>>,
    ) -> PyResult<Self> {
        let gpu = gpu_of(py, device.as_deref())?;
        let (gpt, tok) = py
            .detach(|| {
                Ok::<_, Error>((
                    Gpt::load(&gpu, &gpt_path)?,
                    LatentMotionTokenizer::load(&gpu, &tokenizer_path)?,
                ))
            })
            .map_err(py_err)?;
        Ok(MotoGpt { gpt, tok })
    }

    /// Generates `frames` frames from `frame` and `instruction`: greedy by default, beam search
    /// with `beam=K`, sampling with `sample=True`. Returns (ids int64 (frames, ids per step),
    /// frames uint8 (frames, S, S, 3)).
    #[pyo3(signature = (frame, instruction, frames=8, beam=None, sample=false, temperature=1.0, top_k=0, top_p=1.0, seed=0, kv_cache=true))]
    #[allow(clippy::too_many_arguments)]
    fn generate<'py>(
        &self,
        py: Python<'py>,
        frame: &Bound<'py, PyAny>,
        instruction: String,
        frames: usize,
        beam: Option<usize>,
        sample: bool,
        temperature: f32,
        top_k: usize,
        top_p: f32,
        seed: u64,
        kv_cache: bool,
    ) -> PyResult<Generated<'py>> {
        let decoding = if sample {
            Decoding::Sample {
                beams: beam.unwrap_or(1),
                temperature,
                top_k,
                top_p,
                seed,
            }
        } else if let Some(k) = beam {
            Decoding::Beam(k)
        } else {
            Decoding::Greedy
        };
        let img = frame_of(frame)?;
        let (gpt, tok) = (&self.gpt, &self.tok);
        let out = py.detach(|| {
            let first = img.preprocess(&gpt.cfg.preprocess).map_err(py_err)?;
            generate::generate(
                gpt,
                tok,
                &first,
                &instruction,
                frames,
                &decoding,
                kv_cache,
                |_| {},
            )
            .map_err(py_err)
        })?;
        let ids: Vec<Vec<u8>> = out.iter().map(|g| g.ids.clone()).collect();
        let frames: Vec<Vec<f32>> = out.into_iter().map(|g| g.frame).collect();
        Ok((
            ids_array(py, &ids, gpt.cfg.per_latent_motion_len)?,
            images(py, &frames, &gpt.cfg.preprocess)?,
        ))
    }

    /// Teacher-forced log-likelihood of the motion in `frames`: a dict of `ids` and `per_token`
    /// (pairs, ids per step), `per_step` (pairs,) and `total`.
    fn score<'py>(
        &self,
        py: Python<'py>,
        frames: &Bound<'py, PyAny>,
        instruction: String,
    ) -> PyResult<Bound<'py, PyDict>> {
        let frames = frames_of(frames, 1)?;
        if frames.len() < 2 {
            return Err(value_err(format!(
                "scoring needs at least two frames, got {}",
                frames.len()
            )));
        }
        let (gpt, tok) = (&self.gpt, &self.tok);
        let s = py.detach(|| {
            moto::pipelines::score::score_frames(
                gpt,
                tok,
                &preprocess(&frames, &gpt.cfg.preprocess)?,
                &instruction,
            )
            .map_err(py_err)
        })?;
        let q = gpt.cfg.per_latent_motion_len;
        let d = PyDict::new(py);
        d.set_item("ids", ids_array(py, &s.ids, q)?)?;
        d.set_item("per_token", floats2(py, &s.per_token, q)?)?;
        d.set_item("per_step", Array1::from(s.per_step).into_pyarray(py))?;
        d.set_item("total", s.total)?;
        Ok(d)
    }
}

/// A fine-tuned Moto-GPT as a robot policy, with the official wrapper's chunking, temporal
/// ensemble and gripper mapping.
#[pyclass(frozen, module = "moto_wgpu")]
struct Policy {
    inner: Mutex<EnginePolicy>,
}

impl Policy {
    fn with<T>(
        &self,
        py: Python<'_>,
        f: impl FnOnce(&mut EnginePolicy) -> moto::Result<T> + Send,
    ) -> PyResult<T>
    where
        T: Send,
    {
        py.detach(|| f(&mut self.inner.lock().unwrap_or_else(|p| p.into_inner())))
            .map_err(py_err)
    }
}

/// The image and instruction of an observation dict.
fn observation(obs: &Bound<'_, PyDict>) -> PyResult<(RgbImage, String)> {
    let image = ["observation/image", "image"]
        .iter()
        .find_map(|k| obs.get_item(k).ok().flatten())
        .ok_or_else(|| value_err("the observation has no \"observation/image\" or \"image\""))?;
    let prompt = ["prompt", "task"]
        .iter()
        .find_map(|k| obs.get_item(k).ok().flatten())
        .ok_or_else(|| value_err("the observation has no \"prompt\" or \"task\""))?;
    let prompt: String = prompt
        .extract()
        .map_err(|_| value_err("the observation's prompt is not a string"))?;
    Ok((frame_of(&image)?, prompt))
}

#[pymethods]
impl Policy {
    /// Loads a converted fine-tuned Moto-GPT folder. `chunk`: actions a call keeps (default
    /// sequence_length x chunk_size); `mlmp`: 1 (one pass, official) or 0 (decode latents
    /// first); `kv_cache` for mlmp 0.
    #[staticmethod]
    #[pyo3(signature = (path, chunk=None, binary_gripper=false, temporal_ensemble=false, mlmp=1, kv_cache=true, device=None))]
    #[allow(clippy::too_many_arguments)]
    fn load(
        py: Python<'_>,
        path: PathBuf,
        chunk: Option<usize>,
        binary_gripper: bool,
        temporal_ensemble: bool,
        mlmp: u8,
        kv_cache: bool,
        device: Option<PyRef<'_, Device>>,
    ) -> PyResult<Self> {
        let gpu = gpu_of(py, device.as_deref())?;
        let opts = PolicyOptions {
            chunk,
            mlmp,
            binary_gripper,
            temporal_ensemble,
            kv_cache,
        };
        Ok(Policy {
            inner: Mutex::new(
                py.detach(|| EnginePolicy::load(&gpu, &path, opts))
                    .map_err(py_err)?,
            ),
        })
    }

    /// Starts a new episode: clears the queued actions and the temporal ensemble.
    fn reset(&self) {
        self.inner.lock().unwrap_or_else(|p| p.into_inner()).reset();
    }

    /// One action per call, float32 (action_dim,), as LeRobot's `select_action`: the actions of
    /// a model call are queued and served one per call, and the call after the last of them
    /// runs the model again (every call does with the temporal ensemble). `observation` holds
    /// `"observation/image"` (or `"image"`): uint8 (H, W, 3), and `"prompt"` (or `"task"`).
    fn select_action<'py>(
        &self,
        py: Python<'py>,
        observation: &Bound<'py, PyDict>,
    ) -> PyResult<Bound<'py, PyArray1<f32>>> {
        let (img, prompt) = self::observation(observation)?;
        let s = self.with(py, |p| {
            let frame = img.preprocess(&p.gpt.cfg.preprocess)?;
            p.select_action(&frame, &prompt)
        })?;
        Ok(Array1::from(s.action).into_pyarray(py))
    }

    /// One model call: the actions it returns, float32 (rows, action_dim) (one row with the
    /// temporal ensemble).
    fn predict_chunk<'py>(
        &self,
        py: Python<'py>,
        image: &Bound<'py, PyAny>,
        prompt: String,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let img = frame_of(image)?;
        let (rows, dim) = self.with(py, |p| {
            let frame = img.preprocess(&p.gpt.cfg.preprocess)?;
            Ok((p.step(&frame, &prompt)?.actions, p.gpt.cfg.act_dim))
        })?;
        floats2(py, &rows, dim)
    }

    /// Rows one call returns (the `action_horizon` of a chunk broker).
    #[getter]
    fn actions_per_call(&self) -> usize {
        self.inner
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .actions_per_call()
    }

    #[getter]
    fn action_dim(&self) -> usize {
        self.inner
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .gpt
            .cfg
            .act_dim
    }
}

fn json_to_py<'py>(py: Python<'py>, v: &serde_json::Value) -> PyResult<Bound<'py, PyAny>> {
    let json = py.import("json")?;
    json.call_method1("loads", (v.to_string(),))
}

/// Converts an official checkpoint folder (+ the HF MAE and, for Moto-GPT, T5 folders) into a
/// moto folder, as `moto convert`. Returns a dict of `kind`, `tensors`, `parameters`, `dropped`.
#[pyfunction]
#[pyo3(signature = (official, mae, out, t5=None, dtype="f32", force=false))]
fn convert<'py>(
    py: Python<'py>,
    official: PathBuf,
    mae: PathBuf,
    out: PathBuf,
    t5: Option<PathBuf>,
    dtype: &str,
    force: bool,
) -> PyResult<Bound<'py, PyDict>> {
    use moto::checkpoint::convert::{ConvertOptions, StoreDType};
    let dtype = match dtype {
        "f32" => StoreDType::F32,
        "f16" => StoreDType::F16,
        d => {
            return Err(value_err(format!(
                "dtype must be \"f32\" or \"f16\", got {d:?}"
            )))
        }
    };
    let r = py
        .detach(|| {
            moto::checkpoint::convert::convert(&ConvertOptions {
                official,
                mae,
                t5,
                out,
                dtype,
                force,
            })
        })
        .map_err(py_err)?;
    let d = PyDict::new(py);
    d.set_item("kind", r.kind)?;
    d.set_item("tensors", r.tensors)?;
    d.set_item("parameters", r.params)?;
    d.set_item("dropped", r.dropped)?;
    Ok(d)
}

/// The report `moto inspect` prints; with `verify`, also each file checked against its
/// checksum (a mismatch raises ValueError).
#[pyfunction]
#[pyo3(signature = (path, verify=false))]
fn inspect(py: Python<'_>, path: PathBuf, verify: bool) -> PyResult<String> {
    py.detach(|| {
        let mut s = moto::checkpoint::inspect::inspect(&path)?;
        if verify {
            s.push_str(&moto::checkpoint::inspect::verify(&path)?);
        }
        Ok(s)
    })
    .map_err(py_err)
}

/// Every `stride`-th frame of the inputs as uint8 (T, H, W, 3), read as the CLI reads them:
/// image files, folders of frames, videos (a video decoded only in part raises ValueError).
#[pyfunction]
#[pyo3(signature = (inputs, stride=1))]
fn read_frames<'py>(
    py: Python<'py>,
    inputs: &Bound<'py, PyAny>,
    stride: usize,
) -> PyResult<Bound<'py, PyArray4<u8>>> {
    let paths: Vec<PathBuf> = match inputs.extract::<PathBuf>() {
        Ok(p) => vec![p],
        Err(_) => inputs
            .extract()
            .map_err(|_| value_err("inputs must be a path or a sequence of paths"))?,
    };
    let frames = py.detach(|| read_inputs(&paths, stride).map_err(py_err))?;
    let (h, w) = frames
        .first()
        .map_or((0, 0), |f| (f.image.height, f.image.width));
    let data: Vec<u8> = frames
        .iter()
        .flat_map(|f| f.image.data.iter().copied())
        .collect();
    Ok(Array4::from_shape_vec((frames.len(), h, w, 3), data)
        .map_err(|e| PyRuntimeError::new_err(e.to_string()))?
        .into_pyarray(py))
}

/// Every adapter present, described as `moto info` lists them.
#[pyfunction]
fn adapters(py: Python<'_>) -> Vec<String> {
    py.detach(|| {
        pollster::block_on(moto::gpu::list_adapters())
            .iter()
            .map(|a| moto::gpu::describe_adapter(&a.get_info()))
            .collect()
    })
}

#[pymodule]
fn _moto(m: &Bound<'_, PyModule>) -> PyResult<()> {
    // As `moto` does first thing: llvmpipe's vector width before lavapipe loads, so that the
    // kernels (and results) are the CLI's. GPUs ignore it.
    use moto::gpu::lavapipe::vectors;
    let current = std::env::var_os(vectors::VAR).map(|v| v.to_string_lossy().into_owned());
    if let Some(v) = vectors::choose_width(current).value_to_set() {
        std::env::set_var(vectors::VAR, v);
    }
    if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
        std::env::set_var("XDG_RUNTIME_DIR", std::env::temp_dir());
    }
    m.add_class::<Device>()?;
    m.add_class::<Tokenizer>()?;
    m.add_class::<MotoGpt>()?;
    m.add_class::<Policy>()?;
    m.add_function(wrap_pyfunction!(convert, m)?)?;
    m.add_function(wrap_pyfunction!(inspect, m)?)?;
    m.add_function(wrap_pyfunction!(adapters, m)?)?;
    m.add_function(wrap_pyfunction!(read_frames, m)?)?;
    Ok(())
}
