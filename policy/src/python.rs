//! The pyo3 module `chained_policy`: numpy in and out, errors as Python exceptions that
//! name the bad argument. Conversion and validation only; the work lives in the crate.

use nalgebra::{Matrix3, Matrix4};
use numpy::ndarray::{Array, ArrayD, IxDyn};
use numpy::{IntoPyArray, PyArrayDyn, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::geometry::{self, check_finite, GeometryError, Intrinsics, Pose};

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
        let kc = Intrinsics::from_matrix("intrinsics", &Matrix3::from_row_slice(&k[c * 9..(c + 1) * 9])).map_err(value_error)?;
        let tc = Pose::from_matrix("camera_to_world", &matrix4_arg(&t[c * 16..(c + 1) * 16])).map_err(value_error)?;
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

/// Training samples of every episode file in a folder, read by the Rust dataset reader.
/// Each sample is a dict of numpy arrays (see policy/src/dataset.rs `Sample`).
#[pyfunction]
#[pyo3(signature = (folder, segment_length = crate::dataset::SEGMENT_LENGTH))]
fn read_dataset<'py>(py: Python<'py>, folder: std::path::PathBuf, segment_length: usize) -> PyResult<Vec<Bound<'py, PyDict>>> {
    if segment_length < 2 {
        return Err(PyValueError::new_err(format!("segment_length: must be at least 2, got {segment_length}")));
    }
    let samples = crate::dataset::folder_samples(&folder, segment_length).map_err(|e| PyValueError::new_err(e.to_string()))?;
    let mut out = Vec::with_capacity(samples.len());
    for s in samples {
        let ncam = s.intrinsics.len() / 9;
        let (h, w) = (s.height, s.width);
        let d = PyDict::new(py);
        d.set_item("episode", &s.episode)?;
        d.set_item("start", s.start)?;
        d.set_item("end", s.end)?;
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

#[pymodule]
fn chained_policy(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_function(wrap_pyfunction!(pose_compose, m)?)?;
    m.add_function(wrap_pyfunction!(pose_inverse, m)?)?;
    m.add_function(wrap_pyfunction!(pose_canonical, m)?)?;
    m.add_function(wrap_pyfunction!(pose_to_matrix, m)?)?;
    m.add_function(wrap_pyfunction!(pose_from_matrix, m)?)?;
    m.add_function(wrap_pyfunction!(unproject_depth, m)?)?;
    m.add_function(wrap_pyfunction!(forward_check, m)?)?;
    m.add_function(wrap_pyfunction!(read_dataset, m)?)?;
    Ok(())
}
