//! The pyo3 module `chained_policy`: numpy in and out, errors as Python exceptions that
//! name the bad argument. Conversion and validation only; the work lives in the crate.

use nalgebra::Matrix4;
use numpy::ndarray::{Array, ArrayD, IxDyn};
use numpy::{IntoPyArray, PyArrayDyn, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use crate::geometry::{self, check_finite, GeometryError, Pose};

fn value_error(e: GeometryError) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// A float numpy array (float32 or float64) as f64 values in row-major order + its shape.
fn float_array(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<(Vec<f64>, Vec<usize>)> {
    if let Ok(a) = obj.extract::<PyReadonlyArrayDyn<'_, f64>>() {
        return Ok((a.as_array().iter().copied().collect(), a.shape().to_vec()));
    }
    if let Ok(a) = obj.extract::<PyReadonlyArrayDyn<'_, f32>>() {
        return Ok((a.as_array().iter().map(|&v| v as f64).collect(), a.shape().to_vec()));
    }
    Err(dtype_error(obj, name, "a float32 or float64 numpy array"))
}

fn dtype_error(obj: &Bound<'_, PyAny>, name: &str, expected: &str) -> PyErr {
    let got = match obj.getattr("dtype") {
        Ok(d) => format!("a numpy array of dtype {}", d.str().map(|s| s.to_string()).unwrap_or_default()),
        Err(_) => format!("an object of type {}", obj.get_type().name().map(|s| s.to_string()).unwrap_or_default()),
    };
    PyTypeError::new_err(format!("{name}: expected {expected}, got {got}"))
}

fn shape_error(name: &str, expected: &str, got: &[usize]) -> PyErr {
    PyValueError::new_err(format!("{name}: expected shape {expected}, got {got:?}"))
}

/// Poses from an array of shape (7,) or (N, 7): returns the poses and whether it was batched.
fn poses_arg(obj: &Bound<'_, PyAny>, name: &'static str) -> PyResult<(Vec<Pose>, bool)> {
    let (values, shape) = float_array(obj, name)?;
    let batched = match shape.as_slice() {
        [7] => false,
        [_, 7] => true,
        _ => return Err(shape_error(name, "(7,) or (N, 7) = xyz + quaternion wxyz", &shape)),
    };
    let poses = values.chunks(7).map(|c| Pose::from_array(name, c)).collect::<Result<Vec<_>, _>>().map_err(value_error)?;
    Ok((poses, batched))
}

fn poses_out<'py>(py: Python<'py>, poses: &[Pose], batched: bool) -> Bound<'py, PyArrayDyn<f64>> {
    let flat: Vec<f64> = poses.iter().flat_map(|p| p.to_array()).collect();
    let shape = if batched { vec![poses.len(), 7] } else { vec![7] };
    ArrayD::from_shape_vec(IxDyn(&shape), flat).expect("pose buffer matches its shape").into_pyarray(py)
}

/// Compose poses: `a * b` (apply b, then a). Shapes (7,) or (N, 7), broadcast over N.
#[pyfunction]
fn pose_compose<'py>(py: Python<'py>, a: &Bound<'py, PyAny>, b: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
    let (pa, ba) = poses_arg(a, "a")?;
    let (pb, bb) = poses_arg(b, "b")?;
    let n = pa.len().max(pb.len());
    if (pa.len() != n && pa.len() != 1) || (pb.len() != n && pb.len() != 1) {
        return Err(PyValueError::new_err(format!("a and b: batch sizes {} and {} do not broadcast", pa.len(), pb.len())));
    }
    let out: Vec<Pose> = (0..n).map(|i| pa[i.min(pa.len() - 1)].compose(&pb[i.min(pb.len() - 1)])).collect();
    Ok(poses_out(py, &out, ba || bb))
}

/// Inverse of each pose. Shape (7,) or (N, 7).
#[pyfunction]
fn pose_inverse<'py>(py: Python<'py>, pose: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
    let (p, batched) = poses_arg(pose, "pose")?;
    let out: Vec<Pose> = p.iter().map(Pose::inverse).collect();
    Ok(poses_out(py, &out, batched))
}

/// Normalise and canonicalise (w >= 0). Shape (7,) or (N, 7).
#[pyfunction]
fn pose_canonical<'py>(py: Python<'py>, pose: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
    let (p, batched) = poses_arg(pose, "pose")?;
    Ok(poses_out(py, &p, batched))
}

/// Pose (7,) -> homogeneous matrix (4, 4).
#[pyfunction]
fn pose_to_matrix<'py>(py: Python<'py>, pose: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
    let (p, batched) = poses_arg(pose, "pose")?;
    if batched {
        return Err(PyValueError::new_err("pose: pose_to_matrix takes one pose of shape (7,)"));
    }
    let m = p[0].to_matrix();
    let rows: Vec<f64> = (0..4).flat_map(|r| (0..4).map(move |c| m[(r, c)])).collect();
    Ok(Array::from_shape_vec(IxDyn(&[4, 4]), rows).expect("4x4").into_pyarray(py))
}

fn matrix4_arg(values: &[f64]) -> Matrix4<f64> {
    Matrix4::from_row_slice(values)
}

/// Homogeneous matrix (4, 4) -> pose (7,), checking the rotation block.
#[pyfunction]
fn pose_from_matrix<'py>(py: Python<'py>, matrix: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
    let (v, shape) = float_array(matrix, "matrix")?;
    if shape != [4, 4] {
        return Err(shape_error("matrix", "(4, 4)", &shape));
    }
    let pose = Pose::from_matrix("matrix", &matrix4_arg(&v)).map_err(value_error)?;
    Ok(poses_out(py, &[pose], false))
}

/// World points of depth images.
///
/// depth: (H, W) or (ncam, H, W) float32 metres (0 = no return); intrinsics: (3, 3) or
/// (ncam, 3, 3); camera_to_world: (4, 4) or (ncam, 4, 4), OpenCV camera frame (x right,
/// y down, z forward). Returns (points (..., H, W, 3) float32, valid (..., H, W) bool);
/// invalid pixels get the point (0, 0, 0).
#[pyfunction]
fn unproject_depth<'py>(
    py: Python<'py>,
    depth: &Bound<'py, PyAny>,
    intrinsics: &Bound<'py, PyAny>,
    camera_to_world: &Bound<'py, PyAny>,
) -> PyResult<(Bound<'py, PyArrayDyn<f32>>, Bound<'py, PyArrayDyn<bool>>)> {
    let (d, dshape) = match float_array(depth, "depth") {
        Ok(x) => x,
        Err(_) => {
            return Err(dtype_error(
                depth,
                "depth",
                "float32 metres (ManiSkill's depth texture is int16 millimetres: divide by 1000 first)",
            ))
        }
    };
    let (ncam, h, w, batched) = match dshape.as_slice() {
        [h, w] => (1, *h, *w, false),
        [n, h, w] => (*n, *h, *w, true),
        _ => return Err(shape_error("depth", "(H, W) or (ncam, H, W)", &dshape)),
    };
    if let Some(i) = d.iter().position(|v| v.is_nan()) {
        return Err(PyValueError::new_err(format!(
            "depth: NaN at flat index {i}; mark pixels without a depth return with 0, not NaN"
        )));
    }
    if let Some(i) = d.iter().position(|v| *v < 0.0) {
        return Err(PyValueError::new_err(format!("depth: negative value {} at flat index {i}", d[i])));
    }
    let (k, kshape) = float_array(intrinsics, "intrinsics")?;
    let (t, tshape) = float_array(camera_to_world, "camera_to_world")?;
    let (k_ok, t_ok) = if batched {
        (kshape == [ncam, 3, 3], tshape == [ncam, 4, 4])
    } else {
        (kshape == [3, 3], tshape == [4, 4])
    };
    if !k_ok {
        return Err(shape_error("intrinsics", if batched { "(ncam, 3, 3) matching depth" } else { "(3, 3)" }, &kshape));
    }
    if !t_ok {
        return Err(shape_error("camera_to_world", if batched { "(ncam, 4, 4) matching depth" } else { "(4, 4)" }, &tshape));
    }
    check_finite("intrinsics", &k).map_err(value_error)?;
    check_finite("camera_to_world", &t).map_err(value_error)?;
    let depth_f32: Vec<f32> = d.iter().map(|&v| v as f32).collect();
    let mut points = Vec::with_capacity(ncam * h * w * 3);
    let mut valid = Vec::with_capacity(ncam * h * w);
    for c in 0..ncam {
        let (kc, tc) = geometry::camera_from_rows(&k, &t, c).map_err(value_error)?;
        let (p, v) = geometry::unproject_depth(&depth_f32[c * h * w..(c + 1) * h * w], h, w, &kc, &tc);
        points.extend(p.into_iter().flatten());
        valid.extend(v);
    }
    let (pshape, vshape) = if batched { (vec![ncam, h, w, 3], vec![ncam, h, w]) } else { (vec![h, w, 3], vec![h, w]) };
    Ok((
        ArrayD::from_shape_vec(IxDyn(&pshape), points).expect("points").into_pyarray(py),
        ArrayD::from_shape_vec(IxDyn(&vshape), valid).expect("valid").into_pyarray(py),
    ))
}

/// A tiny seeded attention forward pass through tch (for `harness doctor`).
#[pyfunction]
#[pyo3(signature = (seed = 0))]
fn forward_check<'py>(py: Python<'py>, seed: i64) -> PyResult<Bound<'py, PyDict>> {
    let r = crate::probe::forward_check(seed).map_err(pyo3::exceptions::PyRuntimeError::new_err)?;
    let d = PyDict::new(py);
    d.set_item("shape", r.shape)?;
    d.set_item("checksum", r.checksum)?;
    d.set_item("torch_threads", r.torch_threads)?;
    d.set_item("cuda_available", r.cuda_available)?;
    Ok(d)
}

/// The image trunk's features (strides 2, 4, 8, ..., finest first; float32 (N, C, h, w)
/// each) for RGB images (N, H, W, 3) uint8, with the backbone weights of a safetensors file
/// or the seeded initialisation: for checking a converted backbone against its source.
#[pyfunction]
#[pyo3(signature = (config, images, weights = None, seed = 0))]
fn backbone_features<'py>(
    py: Python<'py>,
    config: &Bound<'py, PyAny>,
    images: &Bound<'py, PyAny>,
    weights: Option<std::path::PathBuf>,
    seed: i64,
) -> PyResult<Vec<Bound<'py, PyArrayDyn<f32>>>> {
    let cfg = config_arg(config)?;
    let img = images.extract::<PyReadonlyArrayDyn<'_, u8>>().map_err(|_| dtype_error(images, "images", "uint8 RGB of shape (N, H, W, 3)"))?;
    let shape: Vec<i64> = img.shape().iter().map(|&d| d as i64).collect();
    if shape.len() != 4 || shape[3] != 3 {
        return Err(shape_error("images", "(N, H, W, 3)", img.shape()));
    }
    let pixels = img.as_slice().map_err(|_| PyValueError::new_err("images: must be C-contiguous"))?.to_vec();
    // tensors stay inside the detached closure (a tch Tensor is not Sync)
    let feats = py
        .detach(|| -> Result<Vec<(Vec<usize>, Vec<f32>)>, crate::error::PolicyError> {
            let t = tch::Tensor::from_slice(&pixels).view(shape.as_slice());
            crate::probe::backbone_features(&cfg, weights.as_deref(), &t, seed)?
                .iter()
                .map(|f| {
                    let dims = f.size().iter().map(|&d| d as usize).collect();
                    Ok((dims, Vec::<f32>::try_from(f.flatten(0, -1))?))
                })
                .collect()
        })
        .map_err(policy_error)?;
    feats
        .into_iter()
        .map(|(dims, v)| Ok(ArrayD::from_shape_vec(IxDyn(&dims), v).expect("feature shape").into_pyarray(py)))
        .collect()
}

/// Names (without the `backbone.` prefix) and shapes of the backbone slot's variables for a
/// config: the layout scripts/convert_clip_weights.py writes.
#[pyfunction]
fn backbone_layout(config: &Bound<'_, PyAny>) -> PyResult<Vec<(String, Vec<i64>)>> {
    Ok(crate::probe::backbone_layout(&config_arg(config)?))
}

/// Training samples of every episode file in a folder, read by the Rust dataset reader.
/// Each sample is a dict of numpy arrays (see policy/src/dataset.rs `Sample`).
#[pyfunction]
#[pyo3(signature = (folder, segment_length = crate::dataset::SEGMENT_LENGTH))]
fn read_dataset<'py>(py: Python<'py>, folder: std::path::PathBuf, segment_length: usize) -> PyResult<Vec<Bound<'py, PyDict>>> {
    let max = crate::config::limits::SEGMENT_LENGTH as usize;
    if !(2..=max).contains(&segment_length) {
        return Err(PyValueError::new_err(format!("segment_length: must be 2 to {max}, got {segment_length}")));
    }
    let samples = crate::dataset::folder_samples(&folder, segment_length).map_err(|e| PyValueError::new_err(e.to_string()))?;
    let mut out = Vec::with_capacity(samples.len());
    for s in samples {
        let ncam = s.intrinsics.len() / 9;
        let (h, w) = (s.height, s.width);
        let d = PyDict::new(py);
        d.set_item("episode", &s.episode)?;
        d.set_item("cameras", s.cameras.clone())?;
        d.set_item("start", s.start)?;
        d.set_item("end", s.end)?;
        d.set_item("view", s.view)?;
        d.set_item("keypose_only", s.keypose_only)?;
        let arr = |v: Vec<f64>, shape: &[usize]| ArrayD::from_shape_vec(IxDyn(shape), v).expect("shape").into_pyarray(py);
        d.set_item("images", ArrayD::from_shape_vec(IxDyn(&[ncam, h, w, 3]), s.images).expect("shape").into_pyarray(py))?;
        d.set_item("depth", ArrayD::from_shape_vec(IxDyn(&[ncam, h, w]), s.depth).expect("shape").into_pyarray(py))?;
        d.set_item("intrinsics", arr(s.intrinsics, &[ncam, 3, 3]))?;
        d.set_item("camera_to_world", arr(s.camera_to_world, &[ncam, 4, 4]))?;
        d.set_item("proprio", arr(s.proprio.to_vec(), &[8]))?;
        d.set_item("keypose", arr(s.keypose.to_vec(), &[8]))?;
        let rows = s.segment.len();
        d.set_item("segment", arr(s.segment.into_iter().flatten().collect(), &[rows, 8]))?;
        let (l, f) = s.instruction_shape;
        d.set_item("instruction_tokens", ArrayD::from_shape_vec(IxDyn(&[l, f]), s.instruction_tokens).expect("shape").into_pyarray(py))?;
        d.set_item("instruction_mask", ArrayD::from_shape_vec(IxDyn(&[l]), s.instruction_mask).expect("shape").into_pyarray(py))?;
        out.push(d);
    }
    Ok(out)
}


// ---------------------------------------------------------------------------------------
// The policy: config presets, training, load + act

pyo3::create_exception!(
    chained_policy,
    TrainingDiverged,
    pyo3::exceptions::PyRuntimeError,
    "Training stopped because the loss went non-finite (lower training.learning_rate)."
);

/// Each kind of error as the Python exception a caller would catch: bad values and
/// mismatched checkpoints ValueError, a missing checkpoint FileNotFoundError, other file
/// trouble OSError, an interrupted training KeyboardInterrupt, a diverged one
/// TrainingDiverged (a RuntimeError), libtorch's own RuntimeError.
fn policy_error(e: crate::error::PolicyError) -> PyErr {
    use crate::error::PolicyError as E;
    match e {
        E::Input(_) | E::Config(_) | E::Dataset(_) | E::Checkpoint(_) => PyValueError::new_err(e.to_string()),
        E::MissingCheckpoint(_) => pyo3::exceptions::PyFileNotFoundError::new_err(e.to_string()),
        E::Io { .. } => pyo3::exceptions::PyOSError::new_err(e.to_string()),
        E::Interrupted(_) => pyo3::exceptions::PyKeyboardInterrupt::new_err(e.to_string()),
        E::Diverged(_) => TrainingDiverged::new_err(e.to_string()),
        E::Torch(_) => pyo3::exceptions::PyRuntimeError::new_err(e.to_string()),
    }
}

fn json_to_py<'py>(py: Python<'py>, text: &str) -> PyResult<Bound<'py, PyAny>> {
    py.import("json")?.call_method1("loads", (text,))
}

fn py_to_json(obj: &Bound<'_, PyAny>) -> PyResult<String> {
    if let Ok(s) = obj.extract::<String>() {
        return Ok(s);
    }
    if let Some(path) = non_finite_number(obj, "") {
        return Err(PyValueError::new_err(format!("policy config: {path} is not a finite number (NaN or infinity); every setting must be finite")));
    }
    obj.py().import("json")?.call_method1("dumps", (obj,))?.extract()
}

/// The dotted path (e.g. "training.learning_rate", "ghost.ball_diameters[1]") of the first
/// NaN or infinite float in nested dicts and lists, which JSON cannot carry.
fn non_finite_number(obj: &Bound<'_, PyAny>, path: &str) -> Option<String> {
    let key = |k: &str| if path.is_empty() { k.to_string() } else { format!("{path}.{k}") };
    if let Ok(d) = obj.cast::<PyDict>() {
        return d.iter().find_map(|(k, v)| non_finite_number(&v, &key(&k.str().map(|s| s.to_string()).unwrap_or_default())));
    }
    if let Ok(l) = obj.cast::<PyList>() {
        return l.iter().enumerate().find_map(|(i, v)| non_finite_number(&v, &format!("{path}[{i}]")));
    }
    match obj.extract::<f64>() {
        Ok(v) if !v.is_finite() && obj.is_instance_of::<pyo3::types::PyFloat>() => Some(if path.is_empty() { "the value".into() } else { path.into() }),
        _ => None,
    }
}

fn config_arg(obj: &Bound<'_, PyAny>) -> PyResult<crate::config::Config> {
    crate::config::Config::from_json(&py_to_json(obj)?).map_err(|e| PyValueError::new_err(e.to_string()))
}

/// The default config of a preset (smoke, cpu, paper) for a method, as a dict.
#[pyfunction]
#[pyo3(signature = (preset, method = "act3d_planner"))]
fn default_config<'py>(py: Python<'py>, preset: &str, method: &str) -> PyResult<Bound<'py, PyAny>> {
    let cfg = crate::config::Config::preset(preset, method).map_err(|e| PyValueError::new_err(e.to_string()))?;
    json_to_py(py, &cfg.to_json())
}

/// Validate a config (dict or JSON text); returns it with nothing changed or raises.
#[pyfunction]
fn validate_config<'py>(py: Python<'py>, config: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
    json_to_py(py, &config_arg(config)?.to_json())
}

/// The first config key in which the encoder or keypose head of config `a` differs from
/// `b`'s, or None when a keypose checkpoint trained with `a` can start a `b` policy
/// (`--init-from`).
#[pyfunction]
fn keypose_architecture_difference(a: &Bound<'_, PyAny>, b: &Bound<'_, PyAny>) -> PyResult<Option<&'static str>> {
    Ok(config_arg(a)?.keypose_architecture_difference(&config_arg(b)?))
}

/// Train a policy on demo folders into `out_dir` (resumable). `progress(dict)` is called
/// every `training.log_every` steps; if it raises, training saves a checkpoint and stops.
#[pyfunction]
#[pyo3(signature = (config, demos, out_dir, progress = None, resume = true, commit = None, stop_after = None, init_from = None))]
fn train<'py>(
    py: Python<'py>,
    config: &Bound<'py, PyAny>,
    demos: Vec<std::path::PathBuf>,
    out_dir: std::path::PathBuf,
    progress: Option<Bound<'py, PyAny>>,
    resume: bool,
    commit: Option<String>,
    stop_after: Option<i64>,
    init_from: Option<std::path::PathBuf>,
) -> PyResult<Bound<'py, PyAny>> {
    let cfg = config_arg(config)?;
    let options = crate::train::TrainOptions { commit, resume, stop_after, init_from };
    let progress: Option<Py<PyAny>> = progress.map(|p| p.unbind());
    let mut callback_error: Option<PyErr> = None;
    // libtorch's autograd refuses to run while the GIL is held: train detached, and attach
    // only to report progress.
    let result = py.detach(|| {
        let mut report = |p: &crate::train::Progress| -> Result<(), String> {
            Python::attach(|py| {
                if let Err(e) = py.check_signals() {
                    callback_error = Some(e);
                    return Err("interrupted".to_string());
                }
                if let Some(cb) = &progress {
                    let d = json_to_py(py, &serde_json::to_string(p).expect("progress serialises")).map_err(|e| e.to_string())?;
                    if let Err(e) = cb.bind(py).call1((d,)) {
                        let msg = e.to_string();
                        callback_error = Some(e);
                        return Err(format!("progress callback raised: {msg}"));
                    }
                }
                Ok(())
            })
        };
        crate::train::train(&cfg, &demos, &out_dir, &options, &mut report)
    });
    match result {
        Ok(summary) => json_to_py(py, &serde_json::to_string(&summary).expect("summary serialises")),
        Err(e) => Err(callback_error.take().unwrap_or_else(|| policy_error(e))),
    }
}

/// Time training steps of a config on demo folders, writing nothing (`harness bench
/// train`): steps/s over `steps` plain steps after `warmup`, then the median time of each
/// part of a step over `split_steps` more. `threads` sets libtorch's intra-op threads first.
#[pyfunction]
#[pyo3(signature = (config, demos, steps = 20, warmup = 3, split_steps = 5, threads = None))]
fn bench_train<'py>(
    py: Python<'py>,
    config: &Bound<'py, PyAny>,
    demos: Vec<std::path::PathBuf>,
    steps: i64,
    warmup: i64,
    split_steps: i64,
    threads: Option<i32>,
) -> PyResult<Bound<'py, PyAny>> {
    let cfg = config_arg(config)?;
    if let Some(t) = threads {
        if !(1..=1024).contains(&t) {
            return Err(PyValueError::new_err(format!("threads: must be between 1 and 1024, got {t}")));
        }
        tch::set_num_threads(t);
    }
    let result = py.detach(|| crate::train::bench(&cfg, &demos, steps, warmup, split_steps));
    let r = result.map_err(policy_error)?;
    json_to_py(py, &serde_json::to_string(&r).expect("bench serialises"))
}

fn dict_item<'py>(obs: &Bound<'py, PyDict>, key: &str) -> PyResult<Bound<'py, PyAny>> {
    obs.get_item(key)?.ok_or_else(|| {
        PyValueError::new_err(format!(
            "observation: missing '{key}' (needs images, depth, intrinsics, camera_to_world, proprio, instruction_tokens, instruction_mask)"
        ))
    })
}

fn observation_arg(obs: &Bound<'_, PyDict>) -> PyResult<crate::policy::Observation> {
    let images = dict_item(obs, "images")?;
    let img = images
        .extract::<PyReadonlyArrayDyn<'_, u8>>()
        .map_err(|_| dtype_error(&images, "images", "uint8 RGB of shape (ncam, H, W, 3)"))?;
    let ishape = img.shape().to_vec();
    let (ncam, h, w) = match ishape.as_slice() {
        [n, h, w, 3] => (*n, *h, *w),
        _ => return Err(shape_error("images", "(ncam, H, W, 3)", &ishape)),
    };
    let depth_obj = dict_item(obs, "depth")?;
    let depth = depth_obj
        .extract::<PyReadonlyArrayDyn<'_, f32>>()
        .map_err(|_| dtype_error(&depth_obj, "depth", "float32 metres of shape (ncam, H, W)"))?;
    if depth.shape() != [ncam, h, w] {
        return Err(shape_error("depth", &format!("({ncam}, {h}, {w}) matching images"), depth.shape()));
    }
    let (k, kshape) = float_array(&dict_item(obs, "intrinsics")?, "intrinsics")?;
    if kshape != [ncam, 3, 3] {
        return Err(shape_error("intrinsics", &format!("({ncam}, 3, 3)"), &kshape));
    }
    let (t, tshape) = float_array(&dict_item(obs, "camera_to_world")?, "camera_to_world")?;
    if tshape != [ncam, 4, 4] {
        return Err(shape_error("camera_to_world", &format!("({ncam}, 4, 4)"), &tshape));
    }
    let (p, pshape) = float_array(&dict_item(obs, "proprio")?, "proprio")?;
    if pshape != [8] {
        return Err(shape_error("proprio", "(8,) = xyz, quaternion wxyz, gripper", &pshape));
    }
    let tok_obj = dict_item(obs, "instruction_tokens")?;
    let (tok, tshape2) = float_array(&tok_obj, "instruction_tokens")?;
    let (l, d) = match tshape2.as_slice() {
        [l, d] => (*l, *d),
        _ => return Err(shape_error("instruction_tokens", "(L, 384)", &tshape2)),
    };
    let mask_obj = dict_item(obs, "instruction_mask")?;
    let mask = mask_obj
        .extract::<PyReadonlyArrayDyn<'_, bool>>()
        .map_err(|_| dtype_error(&mask_obj, "instruction_mask", "a bool array of shape (L,)"))?;
    if mask.shape() != [l] {
        return Err(shape_error("instruction_mask", &format!("({l},) matching instruction_tokens"), mask.shape()));
    }
    let mut proprio = [0.0; 8];
    proprio.copy_from_slice(&p);
    Ok(crate::policy::Observation {
        ncam,
        height: h,
        width: w,
        images: img.as_array().iter().copied().collect(),
        depth: depth.as_array().iter().copied().collect(),
        intrinsics: k,
        camera_to_world: t,
        proprio,
        instruction: tok.iter().map(|&v| v as f32).collect(),
        instruction_shape: (l, d),
        instruction_mask: mask.as_array().iter().copied().collect(),
    })
}

fn points_arg(points: Option<Vec<i64>>) -> PyResult<Option<[i64; 3]>> {
    match points {
        None => Ok(None),
        Some(v) if v.len() == 3 => Ok(Some([v[0], v[1], v[2]])),
        Some(v) => Err(PyValueError::new_err(format!("ghost_points: one count per stage (3), got {v:?}"))),
    }
}

/// A keypose policy: `Policy.load(dir)` or `Policy.untrained(config, workspace_min,
/// workspace_max)`; `act(observation)` returns the keypose and timings.
///
/// Usable from any Python thread: calls are serialised by a lock (libtorch runs one
/// forward pass at a time per policy anyway).
#[pyclass(name = "Policy")]
struct PyPolicy {
    inner: std::sync::Mutex<crate::policy::Policy>,
}

impl PyPolicy {
    fn new(policy: crate::policy::Policy) -> PyPolicy {
        PyPolicy { inner: std::sync::Mutex::new(policy) }
    }

    fn policy(&self) -> PyResult<std::sync::MutexGuard<'_, crate::policy::Policy>> {
        self.inner.lock().map_err(|_| {
            pyo3::exceptions::PyRuntimeError::new_err("the policy failed inside an earlier call and cannot be used; load it again")
        })
    }
}

fn action_dict<'py>(py: Python<'py>, a: &crate::policy::KeyposeAction) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("position", a.position.to_vec().into_pyarray(py))?;
    d.set_item("quaternion", a.quaternion.to_vec().into_pyarray(py))?;
    d.set_item("gripper", a.gripper)?;
    let mut k = a.position.to_vec();
    k.extend(a.quaternion);
    k.push(a.gripper);
    d.set_item("keypose", k.into_pyarray(py))?;
    if let Some(seg) = &a.segment {
        let rows = seg.len();
        let flat: Vec<f64> = seg.iter().flatten().copied().collect();
        d.set_item("segment", ArrayD::from_shape_vec(IxDyn(&[rows, 8]), flat).expect("segment shape").into_pyarray(py))?;
    } else {
        d.set_item("segment", py.None())?;
    }
    let ghosts = PyList::empty(py);
    for g in &a.ghosts {
        let s = PyDict::new(py);
        let k = g.positions.len();
        s.set_item("positions", ArrayD::from_shape_vec(IxDyn(&[k, 3]), g.positions.iter().flatten().copied().collect()).expect("ghost shape").into_pyarray(py))?;
        s.set_item("probabilities", g.probabilities.clone().into_pyarray(py))?;
        ghosts.append(s)?;
    }
    d.set_item("ghosts", ghosts)?;
    let t = PyDict::new(py);
    t.set_item("encoder_s", a.timings.encoder_s)?;
    for (i, s) in a.timings.stages_s.iter().enumerate() {
        t.set_item(format!("ghost_stage_{}_s", i + 1), s)?;
    }
    if a.segment.is_some() {
        t.set_item("denoising_s", a.timings.denoising_s)?;
    }
    t.set_item("total_s", a.total_s)?;
    d.set_item("timings", t)?;
    Ok(d)
}

#[pymethods]
impl PyPolicy {
    #[staticmethod]
    fn load(path: std::path::PathBuf) -> PyResult<PyPolicy> {
        Ok(PyPolicy::new(crate::policy::Policy::load(&path).map_err(policy_error)?))
    }

    #[staticmethod]
    fn untrained(config: &Bound<'_, PyAny>, workspace_min: [f64; 3], workspace_max: [f64; 3]) -> PyResult<PyPolicy> {
        let cfg = config_arg(config)?;
        let ws = crate::workspace::Workspace { min: workspace_min, max: workspace_max };
        let inner = crate::policy::Policy::untrained(cfg, ws, crate::policy::default_device()).map_err(policy_error)?;
        Ok(PyPolicy::new(inner))
    }

    /// The checkpoint's config.json as a dict (config, workspace, data, steps_done, ...).
    #[getter]
    fn meta<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        json_to_py(py, &serde_json::to_string(&self.policy()?.meta).expect("meta serialises"))
    }

    #[getter]
    fn cameras(&self) -> PyResult<Vec<String>> {
        Ok(self.policy()?.config().cameras.clone())
    }

    #[getter]
    fn image_size(&self) -> PyResult<i64> {
        Ok(self.policy()?.config().image_size)
    }

    /// Ghost points per stage at inference.
    #[getter]
    fn get_ghost_points(&self) -> PyResult<Vec<i64>> {
        Ok(self.policy()?.inference_points.to_vec())
    }

    #[setter]
    fn set_ghost_points(&mut self, points: Vec<i64>) -> PyResult<()> {
        let p = points_arg(Some(points))?.expect("given");
        self.policy()?.set_inference_points(p).map_err(policy_error)
    }

    /// The denoiser's sampler: None = DDPM over all K steps (the paper's), n = n
    /// deterministic DDIM steps. Settable on a loaded checkpoint.
    #[getter]
    fn get_sampling_steps(&self) -> PyResult<Option<i64>> {
        Ok(self.policy()?.config().diffuser.as_ref().and_then(|d| d.sampling_steps))
    }

    #[setter]
    fn set_sampling_steps(&mut self, steps: Option<i64>) -> PyResult<()> {
        self.policy()?.set_sampling_steps(steps).map_err(policy_error)
    }

    /// Whether sampled segments are bent to their known ends (`diffuser.blend_ends`) instead
    /// of jumping onto them. Settable on a loaded checkpoint.
    #[getter]
    fn get_blend_ends(&self) -> PyResult<bool> {
        Ok(self.policy()?.config().diffuser.as_ref().is_some_and(|d| d.blend_ends))
    }

    #[setter]
    fn set_blend_ends(&mut self, on: bool) -> PyResult<()> {
        self.policy()?.set_blend_ends(on).map_err(policy_error)
    }

    /// Restart the policy's sampling (ghost points, diffusion noise) from `seed`; the
    /// executor calls it at every episode start so an episode's actions do not depend on
    /// the episodes before it.
    fn reseed(&self, seed: u64) -> PyResult<()> {
        self.policy()?.reseed(seed);
        Ok(())
    }

    /// The next keypose for one observation dict: images (ncam, H, W, 3) uint8, depth
    /// (ncam, H, W) float32 m, intrinsics (ncam, 3, 3), camera_to_world (ncam, 4, 4),
    /// proprio (8,), instruction_tokens (L, 384), instruction_mask (L,) bool.
    fn act<'py>(&self, py: Python<'py>, observation: &Bound<'py, PyDict>) -> PyResult<Bound<'py, PyDict>> {
        let obs = observation_arg(observation)?;
        let a = self.policy()?.act(&obs).map_err(policy_error)?;
        action_dict(py, &a)
    }
}

fn segment_length(policy: &crate::policy::Policy) -> usize {
    policy.config().diffuser.as_ref().map_or(crate::dataset::SEGMENT_LENGTH, |d| d.segment_length as usize)
}

/// Open-loop errors of a checkpoint on every sample of the demo folders, from one
/// prediction pass: a dict with `method`, `keypose` (a list of dicts: episode, start, view,
/// position_error_m, stage_position_errors_m, rotation_error_deg, gripper_correct) and `segment` (episode, start,
/// end_to_keypose_m, to_own_demo_m, to_nearest_demo_m, max_step_m, path_length_ratio,
/// max_turn_deg, max_turn_at_ends, demo_max_turn_deg; None
/// for act3d_planner).
#[pyfunction]
#[pyo3(signature = (checkpoint, demos, ghost_points = None, batch_size = 8, sampling_steps = None, blend_ends = false))]
fn open_loop_errors<'py>(
    py: Python<'py>,
    checkpoint: std::path::PathBuf,
    demos: Vec<std::path::PathBuf>,
    ghost_points: Option<Vec<i64>>,
    batch_size: usize,
    sampling_steps: Option<i64>,
    blend_ends: bool,
) -> PyResult<Bound<'py, PyAny>> {
    let mut policy = crate::policy::Policy::load(&checkpoint).map_err(policy_error)?;
    if let Some(p) = points_arg(ghost_points)? {
        policy.set_inference_points(p).map_err(policy_error)?;
    }
    if sampling_steps.is_some() {
        policy.set_sampling_steps(sampling_steps).map_err(policy_error)?;
    }
    if blend_ends {
        policy.set_blend_ends(true).map_err(policy_error)?;
    }
    let (samples, _) = crate::train::load_samples(&demos, segment_length(&policy)).map_err(policy_error)?;
    let (keyposes, segments) = crate::policy::open_loop_errors(&policy, &samples, batch_size).map_err(policy_error)?;
    let out = serde_json::json!({"method": policy.config().method, "keypose": keyposes, "segment": segments});
    json_to_py(py, &out.to_string())
}

#[pymodule]
fn chained_policy(m: &Bound<'_, PyModule>) -> PyResult<()> {
    // libtorch_python must be initialised by torch itself before any tensor work here.
    m.py().import("torch")?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    // the crate's learned methods and presets (harness.methods names them for the CLI; a test holds them equal)
    m.add("METHODS", crate::config::Method::ALL.iter().map(|m| m.as_str()).collect::<Vec<_>>())?;
    m.add("PRESETS", crate::config::Preset::ALL.iter().map(|p| p.as_str()).collect::<Vec<_>>())?;
    m.add_function(wrap_pyfunction!(pose_compose, m)?)?;
    m.add_function(wrap_pyfunction!(pose_inverse, m)?)?;
    m.add_function(wrap_pyfunction!(pose_canonical, m)?)?;
    m.add_function(wrap_pyfunction!(pose_to_matrix, m)?)?;
    m.add_function(wrap_pyfunction!(pose_from_matrix, m)?)?;
    m.add_function(wrap_pyfunction!(unproject_depth, m)?)?;
    m.add_function(wrap_pyfunction!(forward_check, m)?)?;
    m.add_function(wrap_pyfunction!(backbone_features, m)?)?;
    m.add_function(wrap_pyfunction!(backbone_layout, m)?)?;
    m.add_function(wrap_pyfunction!(read_dataset, m)?)?;
    m.add("TrainingDiverged", m.py().get_type::<TrainingDiverged>())?;
    m.add_function(wrap_pyfunction!(default_config, m)?)?;
    m.add_function(wrap_pyfunction!(validate_config, m)?)?;
    m.add_function(wrap_pyfunction!(keypose_architecture_difference, m)?)?;
    m.add_function(wrap_pyfunction!(train, m)?)?;
    m.add_function(wrap_pyfunction!(bench_train, m)?)?;
    m.add_function(wrap_pyfunction!(open_loop_errors, m)?)?;
    m.add_class::<PyPolicy>()?;
    Ok(())
}
