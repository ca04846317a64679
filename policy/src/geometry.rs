//! The geometry the whole project shares: end-effector poses, SE(3), camera unprojection.
//!
//! Conventions (MODEL.md, "Spaces and conventions"):
//! - A pose is position (metres, world frame) + unit quaternion in **wxyz** order
//!   (SAPIEN/ManiSkill). As a flat array it is `[x, y, z, qw, qx, qy, qz]`.
//! - Quaternions are canonicalised to `w >= 0` (q and -q are the same rotation).
//! - Cameras use the OpenCV frame (x right, y down, z forward); `camera_to_world` maps
//!   that frame to the world, and depth is the z coordinate in it, in metres.

use nalgebra::{Isometry3, Matrix3, Matrix4, Point3, Quaternion, Translation3, UnitQuaternion, Vector3};

/// Errors a caller can trigger; each names the argument that was wrong.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum GeometryError {
    #[error("{name}: expected shape {expected}, got {got:?}")]
    Shape { name: &'static str, expected: &'static str, got: Vec<usize> },
    #[error("{name}: contains a non-finite value (NaN or inf) at flat index {index}")]
    NonFinite { name: &'static str, index: usize },
    #[error("{name}: quaternion has norm {norm:.3e}; a rotation needs a non-zero quaternion (wxyz)")]
    ZeroQuaternion { name: &'static str, norm: f64 },
    #[error("{name}: {what}")]
    Invalid { name: &'static str, what: String },
}

/// Check every value is finite, naming the argument otherwise.
pub fn check_finite(name: &'static str, values: &[f64]) -> Result<(), GeometryError> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(GeometryError::NonFinite { name, index }),
        None => Ok(()),
    }
}

/// A rigid transform / end-effector pose: rotation then translation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub position: Vector3<f64>,
    pub rotation: UnitQuaternion<f64>,
}

impl Pose {
    pub fn identity() -> Self {
        Self { position: Vector3::zeros(), rotation: UnitQuaternion::identity() }
    }

    /// From position and a wxyz quaternion (normalised and canonicalised here).
    pub fn from_parts(name: &'static str, p: [f64; 3], wxyz: [f64; 4]) -> Result<Self, GeometryError> {
        check_finite(name, &p)?;
        check_finite(name, &wxyz)?;
        let q = Quaternion::new(wxyz[0], wxyz[1], wxyz[2], wxyz[3]);
        let norm = q.norm();
        if norm < 1e-9 {
            return Err(GeometryError::ZeroQuaternion { name, norm });
        }
        Ok(Self { position: Vector3::from(p), rotation: canonical(UnitQuaternion::from_quaternion(q)) })
    }

    /// From `[x, y, z, qw, qx, qy, qz]`.
    pub fn from_array(name: &'static str, a: &[f64]) -> Result<Self, GeometryError> {
        if a.len() != 7 {
            return Err(GeometryError::Shape { name, expected: "(7,) = xyz + quaternion wxyz", got: vec![a.len()] });
        }
        Self::from_parts(name, [a[0], a[1], a[2]], [a[3], a[4], a[5], a[6]])
    }

    /// `[x, y, z, qw, qx, qy, qz]`, with `qw >= 0`.
    pub fn to_array(&self) -> [f64; 7] {
        let q = canonical(self.rotation);
        let p = self.position;
        [p.x, p.y, p.z, q.w, q.i, q.j, q.k]
    }

    /// `self * other`: apply `other` first, then `self` (frames compose left to right:
    /// `world_T_hand = world_T_base * base_T_hand`).
    pub fn compose(&self, other: &Pose) -> Pose {
        Pose {
            position: self.position + self.rotation * other.position,
            rotation: canonical(self.rotation * other.rotation),
        }
    }

    pub fn inverse(&self) -> Pose {
        let r_inv = self.rotation.inverse();
        Pose { position: -(r_inv * self.position), rotation: canonical(r_inv) }
    }

    pub fn transform_point(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * p + self.position
    }

    pub fn to_matrix(&self) -> Matrix4<f64> {
        self.isometry().to_homogeneous()
    }

    pub fn isometry(&self) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::from(self.position), self.rotation)
    }

    /// From a homogeneous 4x4 whose upper-left block is a rotation (checked to 1e-4).
    pub fn from_matrix(name: &'static str, m: &Matrix4<f64>) -> Result<Self, GeometryError> {
        check_finite(name, m.as_slice())?;
        let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
        let orth = (r.transpose() * r - Matrix3::identity()).abs().max();
        if orth > 1e-4 || r.determinant() < 0.0 {
            return Err(GeometryError::Invalid {
                name,
                what: format!("upper-left 3x3 is not a rotation (|R^T R - I| = {orth:.2e}, det = {:.3})", r.determinant()),
            });
        }
        let bottom = m.fixed_view::<1, 4>(3, 0);
        if (bottom[0].abs() + bottom[1].abs() + bottom[2].abs() + (bottom[3] - 1.0).abs()) > 1e-6 {
            return Err(GeometryError::Invalid { name, what: "last row must be [0, 0, 0, 1]".into() });
        }
        let rotation = UnitQuaternion::from_matrix(&r);
        Ok(Pose { position: m.fixed_view::<3, 1>(0, 3).into_owned(), rotation: canonical(rotation) })
    }

    /// Geodesic angle between two rotations in radians (q and -q are the same).
    pub fn rotation_angle_to(&self, other: &Pose) -> f64 {
        self.rotation.angle_to(&other.rotation)
    }
}

/// The representative with `w >= 0` (for `w == 0`, the first non-zero of x, y, z positive).
pub fn canonical(q: UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    let c = q.quaternion().coords; // (x, y, z, w)
    let sign = if c.w != 0.0 {
        c.w.signum()
    } else if c.x != 0.0 {
        c.x.signum()
    } else if c.y != 0.0 {
        c.y.signum()
    } else {
        c.z.signum()
    };
    if sign < 0.0 {
        UnitQuaternion::new_unchecked(-q.into_inner())
    } else {
        q
    }
}

/// Camera intrinsics (pinhole, OpenCV convention, pixel centres at integer + 0.5).
#[derive(Debug, Clone, Copy)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    pub fn from_matrix(name: &'static str, k: &Matrix3<f64>) -> Result<Self, GeometryError> {
        check_finite(name, k.as_slice())?;
        let (fx, fy) = (k[(0, 0)], k[(1, 1)]);
        if fx <= 0.0 || fy <= 0.0 || (k[(2, 2)] - 1.0).abs() > 1e-9 || k[(1, 0)] != 0.0 || k[(2, 0)] != 0.0 || k[(2, 1)] != 0.0 {
            return Err(GeometryError::Invalid {
                name,
                what: format!("not a pinhole intrinsics matrix [[fx,s,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0: {k}"),
            });
        }
        Ok(Self { fx, fy, cx: k[(0, 2)], cy: k[(1, 2)] })
    }
}

/// Camera `c`'s intrinsics and camera-to-world pose out of row-major (ncam, 3, 3) and
/// (ncam, 4, 4) buffers, checked: a pinhole matrix and a rigid, non-mirrored pose.
pub fn camera_from_rows(intrinsics: &[f64], camera_to_world: &[f64], c: usize) -> Result<(Intrinsics, Pose), GeometryError> {
    let k = Intrinsics::from_matrix("intrinsics", &Matrix3::from_row_slice(&intrinsics[c * 9..(c + 1) * 9]))?;
    let t = Pose::from_matrix("camera_to_world", &Matrix4::from_row_slice(&camera_to_world[c * 16..(c + 1) * 16]))?;
    Ok((k, t))
}

/// World points of a depth image: one point per pixel, row-major (H*W), and a validity
/// flag per pixel (depth finite and > 0). Invalid pixels get the point (0, 0, 0).
///
/// Pixel (row v, column u) looks along the ray through its centre (u + 0.5, v + 0.5).
pub fn unproject_depth(
    depth: &[f32],
    height: usize,
    width: usize,
    k: &Intrinsics,
    camera_to_world: &Pose,
) -> (Vec<[f32; 3]>, Vec<bool>) {
    assert_eq!(depth.len(), height * width, "depth buffer does not match height x width");
    let iso = camera_to_world.isometry();
    let mut points = Vec::with_capacity(depth.len());
    let mut valid = Vec::with_capacity(depth.len());
    for v in 0..height {
        let y = (v as f64 + 0.5 - k.cy) / k.fy;
        for u in 0..width {
            let z = depth[v * width + u] as f64;
            if z.is_finite() && z > 0.0 {
                let x = (u as f64 + 0.5 - k.cx) / k.fx;
                let p = iso * Point3::new(x * z, y * z, z);
                points.push([p.x as f32, p.y as f32, p.z as f32]);
                valid.push(true);
            } else {
                points.push([0.0; 3]);
                valid.push(false);
            }
        }
    }
    (points, valid)
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    fn pose(p: [f64; 3], axis: [f64; 3], angle: f64) -> Pose {
        Pose {
            position: Vector3::from(p),
            rotation: UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(Vector3::from(axis)), angle),
        }
    }

    #[test]
    fn wxyz_round_trip_and_canonical_sign() {
        let q = [-0.5, 0.5, -0.5, 0.5]; // w < 0: must come back negated
        let p = Pose::from_parts("q", [1.0, 2.0, 3.0], q).unwrap();
        let a = p.to_array();
        assert_eq!(&a[..3], &[1.0, 2.0, 3.0]);
        assert_relative_eq!(a[3], 0.5, epsilon = 1e-12);
        assert_relative_eq!(a[4], -0.5, epsilon = 1e-12);
        assert_relative_eq!(a[5], 0.5, epsilon = 1e-12);
        assert_relative_eq!(a[6], -0.5, epsilon = 1e-12);
        // the order is wxyz: a 90 degree turn about z is (cos 45, 0, 0, sin 45)
        let z90 = Pose::from_parts("z90", [0.0; 3], [0.5f64.sqrt(), 0.0, 0.0, 0.5f64.sqrt()]).unwrap();
        let x = z90.transform_point(&Vector3::x());
        assert_relative_eq!(x, Vector3::y(), epsilon = 1e-12);
    }

    #[test]
    fn canonical_handles_w_zero() {
        let q = UnitQuaternion::new_unchecked(Quaternion::new(0.0, -1.0, 0.0, 0.0));
        let c = canonical(q).quaternion().coords;
        assert_eq!((c.w, c.x), (0.0, 1.0));
    }

    #[test]
    fn compose_inverse_is_identity() {
        let a = pose([0.3, -0.2, 0.9], [1.0, 2.0, -0.5], 2.1);
        let b = pose([-1.0, 0.5, 0.1], [0.0, 1.0, 1.0], -0.7);
        let i = a.compose(&a.inverse());
        assert_relative_eq!(i.position, Vector3::zeros(), epsilon = 1e-12);
        assert!(i.rotation.angle() < 1e-12);
        // (a b)^-1 = b^-1 a^-1
        let lhs = a.compose(&b).inverse();
        let rhs = b.inverse().compose(&a.inverse());
        assert_relative_eq!(lhs.position, rhs.position, epsilon = 1e-12);
        assert!(lhs.rotation_angle_to(&rhs) < 1e-12);
        // composition matches 4x4 matrix products
        let m = a.to_matrix() * b.to_matrix();
        assert_relative_eq!(a.compose(&b).to_matrix(), m, epsilon = 1e-12);
        // and applying the composition equals applying b then a
        let p = Vector3::new(0.2, 0.4, -0.3);
        assert_relative_eq!(a.compose(&b).transform_point(&p), a.transform_point(&b.transform_point(&p)), epsilon = 1e-12);
    }

    #[test]
    fn matrix_round_trip_and_rejects_non_rotations() {
        let a = pose([0.1, 0.2, 0.3], [0.3, -1.0, 0.2], 1.3);
        let back = Pose::from_matrix("m", &a.to_matrix()).unwrap();
        assert_relative_eq!(back.position, a.position, epsilon = 1e-12);
        assert!(back.rotation_angle_to(&a) < 1e-9);
        let mut m = a.to_matrix();
        m[(0, 0)] *= 2.0;
        assert!(matches!(Pose::from_matrix("m", &m), Err(GeometryError::Invalid { name: "m", .. })));
        m = a.to_matrix();
        m[(1, 3)] = f64::NAN;
        assert_eq!(Pose::from_matrix("m", &m), Err(GeometryError::NonFinite { name: "m", index: 13 }));
    }

    #[test]
    fn bad_quaternions_are_named() {
        assert!(matches!(Pose::from_parts("keypose", [0.0; 3], [0.0; 4]), Err(GeometryError::ZeroQuaternion { name: "keypose", .. })));
        assert!(matches!(Pose::from_array("proprio", &[0.0; 6]), Err(GeometryError::Shape { name: "proprio", .. })));
        assert_eq!(
            Pose::from_parts("p", [0.0, f64::NAN, 0.0], [1.0, 0.0, 0.0, 0.0]),
            Err(GeometryError::NonFinite { name: "p", index: 1 })
        );
    }

    #[test]
    fn unprojection_inverts_projection() {
        let k = Intrinsics { fx: 100.0, fy: 110.0, cx: 32.0, cy: 30.0 };
        let cam = pose([0.5, -0.3, 1.2], [1.0, 0.2, 0.1], 2.5);
        let (h, w) = (60, 64);
        // a tilted plane in the camera frame gives varying depths
        let depth: Vec<f32> = (0..h * w).map(|i| 0.8 + 0.001 * (i % w) as f32 + 0.002 * (i / w) as f32).collect();
        let mut depth_with_holes = depth.clone();
        depth_with_holes[5] = 0.0;
        depth_with_holes[7] = f32::NAN;
        let (points, valid) = unproject_depth(&depth_with_holes, h, w, &k, &cam);
        assert!(!valid[5] && !valid[7] && valid[6]);
        let inv = cam.inverse();
        for (i, (p, ok)) in points.iter().zip(&valid).enumerate() {
            if !ok {
                continue;
            }
            let pc = inv.transform_point(&Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64));
            let (u, v) = (i % w, i / w);
            assert_relative_eq!(pc.z, depth[i] as f64, epsilon = 1e-5);
            assert_relative_eq!(k.fx * pc.x / pc.z + k.cx, u as f64 + 0.5, epsilon = 1e-3);
            assert_relative_eq!(k.fy * pc.y / pc.z + k.cy, v as f64 + 0.5, epsilon = 1e-3);
        }
    }

    #[test]
    fn intrinsics_are_validated() {
        let bad = Matrix3::new(100.0, 0.0, 32.0, 0.0, -5.0, 30.0, 0.0, 0.0, 1.0);
        assert!(matches!(Intrinsics::from_matrix("intrinsics", &bad), Err(GeometryError::Invalid { name: "intrinsics", .. })));
    }
}
