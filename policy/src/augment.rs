//! Training-time augmentation of a batch (config: `training.augment`), so that the network
//! meets the small shifts closed loop brings (the live arm a few millimetres and degrees off
//! the recorded one, the scene seen at another scale):
//! - random crop and rescale of each RGB-D view, the paper's augmentation in simulation: a
//!   window of side `scale` x the image (|offset| <= |1 - scale|) is resampled to the image
//!   size, colour bilinearly and depth by nearest pixel (no mixed depths across edges), and
//!   the intrinsics change with it, so every pixel's lifted point stays where it was in the
//!   world;
//! - Gaussian noise on the proprioception's TCP position and a random-axis rotation of its
//!   orientation.
//! Targets (keypose, segment) are never changed by these. Apart from them, for the denoiser
//! (`training.keypose_noise`): the keypose it is conditioned on perturbed the same way, and
//! its target segment bent to end there (`retarget_segments`). Draws come from the caller's
//! `Rng`, so a step's augmentation is a pure function of (training seed, step).

use nalgebra::{Quaternion, Unit, UnitQuaternion, Vector3};
use tch::{Kind, Tensor};

use crate::rng::Rng;

/// One view's crop window: side `scale` (fraction of the image side) and centre offset
/// (`tx`, `ty`) in normalised image coordinates ([-1, 1] spans the image).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Crop {
    pub scale: f64,
    pub tx: f64,
    pub ty: f64,
}

/// `n` crop windows with scale uniform in [lo, hi] and offsets uniform within |1 - scale|
/// (a zoom-in window stays inside the image; a zoom-out window contains it).
pub fn draw_crops(rng: &mut Rng, n: usize, [lo, hi]: [f64; 2]) -> Vec<Crop> {
    (0..n)
        .map(|_| {
            let scale = lo + (hi - lo) * rng.uniform();
            let room = (1.0 - scale).abs();
            let tx = room * (2.0 * rng.uniform() - 1.0);
            let ty = room * (2.0 * rng.uniform() - 1.0);
            Crop { scale, tx, ty }
        })
        .collect()
}

/// Views cropped and rescaled: images (N, H, W, 3) uint8, depth (N, H, W) metres (0 = no
/// return), intrinsics (N, 3, 3), one `Crop` per view. Returns the same three, changed.
///
/// With pixel centres at u + 0.5 (as `lifting::unproject` and grid sampling without aligned
/// corners), output pixel coordinate c samples the input at s c + (1 - s + t) W / 2, so the
/// new intrinsics are A K with A = [[1/s, 0, -(1 - s + tx) W / 2s], [0, 1/s, -(1 - s + ty) H / 2s], [0, 0, 1]].
pub fn crop_views(images: &Tensor, depth: &Tensor, intrinsics: &Tensor, crops: &[Crop]) -> (Tensor, Tensor, Tensor) {
    let s = depth.size();
    let (n, h, w) = (s[0], s[1], s[2]);
    assert_eq!(n as usize, crops.len(), "one crop per view");
    let device = depth.device();
    let theta: Vec<f32> = crops.iter().flat_map(|c| [c.scale, 0.0, c.tx, 0.0, c.scale, c.ty].map(|v| v as f32)).collect();
    let theta = Tensor::from_slice(&theta).view([n, 2, 3]).to_device(device);
    let grid = Tensor::affine_grid_generator(&theta, [n, 1, h, w], false);
    const BILINEAR: i64 = 0;
    const NEAREST: i64 = 1;
    const ZEROS: i64 = 0;
    let rgb = images.permute([0, 3, 1, 2]).to_kind(Kind::Float);
    let rgb = Tensor::grid_sampler(&rgb, &grid, BILINEAR, ZEROS, false).round().clamp(0.0, 255.0).to_kind(Kind::Uint8);
    let rgb = rgb.permute([0, 2, 3, 1]).contiguous();
    let d = Tensor::grid_sampler(&depth.to_kind(Kind::Float).unsqueeze(1), &grid, NEAREST, ZEROS, false).squeeze_dim(1);
    let a: Vec<f32> = crops
        .iter()
        .flat_map(|c| {
            let s = c.scale;
            [1.0 / s, 0.0, -(1.0 - s + c.tx) * w as f64 / (2.0 * s), 0.0, 1.0 / s, -(1.0 - s + c.ty) * h as f64 / (2.0 * s), 0.0, 0.0, 1.0].map(|v| v as f32)
        })
        .collect();
    let a = Tensor::from_slice(&a).view([n, 3, 3]).to_device(device);
    let k = a.matmul(&intrinsics.to_kind(Kind::Float));
    (rgb, d, k)
}

/// Poses (B, 8: xyz, quaternion wxyz, gripper: the proprioception, or a keypose) with
/// Gaussian noise of `position_std` metres per axis on xyz and the orientation turned by a
/// rotation about a uniformly random axis whose angle is Gaussian with `rotation_std_deg`
/// degrees; the quaternion is kept unit with w >= 0, as the executor reports it; the gripper
/// is unchanged.
pub fn perturb_poses(poses: &Tensor, rng: &mut Rng, position_std: f64, rotation_std_deg: f64) -> Tensor {
    let b = poses.size()[0];
    let rows = float_rows(poses);
    let mut out = Vec::with_capacity(rows.len());
    for r in rows.chunks(8) {
        let mut p = [r[0] as f64, r[1] as f64, r[2] as f64];
        for v in &mut p {
            *v += position_std * rng.normal();
        }
        let q = UnitQuaternion::from_quaternion(Quaternion::new(r[3] as f64, r[4] as f64, r[5] as f64, r[6] as f64));
        let axis = Vector3::new(rng.normal(), rng.normal(), rng.normal());
        let angle = rotation_std_deg.to_radians() * rng.normal();
        let turned = match Unit::try_new(axis, 1e-9) {
            Some(axis) if angle != 0.0 => UnitQuaternion::from_axis_angle(&axis, angle) * q,
            _ => q,
        };
        let c = turned.into_inner().coords; // (x, y, z, w)
        let sign = if c[3] < 0.0 { -1.0 } else { 1.0 };
        out.extend([p[0], p[1], p[2], sign * c[3], sign * c[0], sign * c[1], sign * c[2], r[7] as f64].map(|v| v as f32));
    }
    Tensor::from_slice(&out).view([b, 8]).to_device(poses.device())
}

fn float_rows(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.to_kind(Kind::Float).to_device(tch::Device::Cpu).contiguous().view([-1])).expect("a float tensor")
}

fn quaternion(r: &[f32]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(r[0] as f64, r[1] as f64, r[2] as f64, r[3] as f64))
}

/// The offset (xyz) and turn (world frame, the shorter way round) taking pose `old` to `new`.
fn offset_and_turn(old: &[f32], new: &[f32]) -> ([f64; 3], UnitQuaternion<f64>) {
    let offset = std::array::from_fn(|a| (new[a] - old[a]) as f64);
    let turn = quaternion(&new[3..7]) * quaternion(&old[3..7]).inverse();
    (offset, if turn.w < 0.0 { UnitQuaternion::from_quaternion(-turn.into_inner()) } else { turn })
}

/// Segments (B, S, 8) bent to start at `starts` and end at `ends` (B, 8 each; None: that end
/// stays): waypoint i of S moves by (1 - w) of the start's offset plus w of the end's, w = i /
/// (S - 1), and turns by those fractions of the rotations taking the old start's and end's
/// orientations to the new ones (world frame, the shorter way round). So the first waypoint
/// becomes the start, the last the end, and each step changes by 1 / (S - 1) of the offsets.
/// Gripper values are unchanged.
pub fn retarget_segments(segments: &Tensor, starts: Option<&Tensor>, ends: Option<&Tensor>) -> Tensor {
    let size = segments.size();
    let (b, s) = (size[0] as usize, size[1] as usize);
    let seg = float_rows(segments);
    let (starts, ends) = (starts.map(float_rows), ends.map(float_rows));
    let none = ([0.0; 3], UnitQuaternion::identity());
    let mut out = Vec::with_capacity(seg.len());
    for i in 0..b {
        let rows = &seg[i * s * 8..(i + 1) * s * 8];
        let (start_offset, start_turn) = starts.as_ref().map_or(none, |v| offset_and_turn(&rows[..8], &v[i * 8..(i + 1) * 8]));
        let (end_offset, end_turn) = ends.as_ref().map_or(none, |v| offset_and_turn(&rows[(s - 1) * 8..], &v[i * 8..(i + 1) * 8]));
        for (j, r) in rows.chunks(8).enumerate() {
            let w = j as f64 / (s - 1).max(1) as f64;
            let q = start_turn.powf(1.0 - w) * end_turn.powf(w) * quaternion(&r[3..7]);
            let c = q.into_inner().coords; // (x, y, z, w)
            let p: [f64; 3] = std::array::from_fn(|a| r[a] as f64 + (1.0 - w) * start_offset[a] + w * end_offset[a]);
            out.extend([p[0], p[1], p[2], c[3], c[0], c[1], c[2], r[7] as f64].map(|v| v as f32));
        }
    }
    Tensor::from_slice(&out).view([b as i64, s as i64, 8]).to_device(segments.device())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lifting::unproject;

    fn intrinsics(n: i64, f: f64, cx: f64, cy: f64) -> Tensor {
        Tensor::from_slice(&[f as f32, 0.0, cx as f32, 0.0, f as f32, cy as f32, 0.0, 0.0, 1.0]).view([1, 3, 3]).repeat([n, 1, 1])
    }

    #[test]
    fn identity_crop_changes_nothing() {
        let (n, h, w) = (2, 16, 24);
        let images = Tensor::randint(256, [n, h, w, 3], (Kind::Uint8, tch::Device::Cpu));
        let depth = Tensor::rand([n, h, w], (Kind::Float, tch::Device::Cpu)) + 0.5;
        let k = intrinsics(n, 20.0, 12.0, 8.0);
        let crops = vec![Crop { scale: 1.0, tx: 0.0, ty: 0.0 }; n as usize];
        let (i2, d2, k2) = crop_views(&images, &depth, &k, &crops);
        assert!(i2.equal(&images));
        assert!(d2.equal(&depth));
        assert!(k2.allclose(&k, 1e-6, 1e-6, false));
    }

    /// A wall facing the camera at 1.5 m: every pixel of a cropped view must lift onto the
    /// wall at the same world point as the original view's ray through the pixel's source
    /// location (the crop moves which part of the world a pixel sees, not where it is).
    #[test]
    fn cropped_views_lift_to_the_same_world_points() {
        let (n, h, w) = (3, 32, 40);
        let images = Tensor::zeros([n, h, w, 3], (Kind::Uint8, tch::Device::Cpu));
        let depth = Tensor::full([n, h, w], 1.5, (Kind::Float, tch::Device::Cpu));
        let k = intrinsics(n, 30.0, 21.0, 15.5);
        let pose = Tensor::eye(4, (Kind::Float, tch::Device::Cpu)).unsqueeze(0).repeat([n, 1, 1]);
        let crops = vec![Crop { scale: 0.8, tx: 0.15, ty: -0.1 }, Crop { scale: 0.6, tx: -0.3, ty: 0.4 }, Crop { scale: 1.0, tx: 0.0, ty: 0.0 }];
        let (_, d2, k2) = crop_views(&images, &depth, &k, &crops);
        let (xyz, valid) = unproject(&d2, &k2, &pose);
        assert!(bool::try_from(valid.all()).unwrap(), "a zoom-in window has depth everywhere");
        for (i, c) in crops.iter().enumerate() {
            for (v, u) in [(0i64, 0i64), (5, 31), (h - 1, w - 1), (17, 3)] {
                // the source location of output pixel (u, v) in the original view
                let (cu, cv) = (u as f64 + 0.5, v as f64 + 0.5);
                let su = c.scale * cu + (1.0 - c.scale + c.tx) * w as f64 / 2.0;
                let sv = c.scale * cv + (1.0 - c.scale + c.ty) * h as f64 / 2.0;
                let expected = [(su - 21.0) / 30.0 * 1.5, (sv - 15.5) / 30.0 * 1.5, 1.5];
                let got = Vec::<f32>::try_from(xyz.get(i as i64).get(v).get(u)).unwrap();
                for a in 0..3 {
                    assert!((got[a] as f64 - expected[a]).abs() < 1e-4, "view {i} pixel ({u}, {v}) axis {a}: {got:?} vs {expected:?}");
                }
            }
        }
    }

    #[test]
    fn zooming_out_leaves_the_border_without_depth() {
        let (n, h, w) = (1, 16, 16);
        let depth = Tensor::ones([n, h, w], (Kind::Float, tch::Device::Cpu));
        let images = Tensor::full([n, h, w, 3], 200, (Kind::Uint8, tch::Device::Cpu));
        let (i2, d2, _) = crop_views(&images, &depth, &intrinsics(n, 10.0, 8.0, 8.0), &[Crop { scale: 1.25, tx: 0.0, ty: 0.0 }]);
        assert_eq!(d2.get(0).get(0).get(0).double_value(&[]), 0.0);
        assert_eq!(d2.get(0).get(8).get(8).double_value(&[]), 1.0);
        assert_eq!(i2.get(0).get(8).get(8).get(0).int64_value(&[]), 200);
    }

    /// A straight segment bent onto a new end: the first waypoint stays, the last is the new
    /// end, each step's position and turn change by 1 / (S - 1) of the end's offset and turn.
    #[test]
    fn retargeted_segments_start_where_they_did_and_end_at_the_new_end() {
        let s = 5;
        let q0 = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 0.3);
        let c = q0.into_inner().coords;
        let rows: Vec<f32> = (0..s).flat_map(|i| [0.1 * i as f32, 0.0, 0.2, c[3] as f32, c[0] as f32, c[1] as f32, c[2] as f32, 1.0]).collect();
        let seg = Tensor::from_slice(&rows).view([1, s, 8]);
        let turn = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.4);
        let e = (turn * q0).into_inner().coords;
        let end = Tensor::from_slice(&[0.4f32, 0.08, 0.16, e[3] as f32, e[0] as f32, e[1] as f32, e[2] as f32, 0.0]).view([1, 8]);
        let out = float_rows(&retarget_segments(&seg, None, Some(&end)));
        let pose = |j: usize| &out[j * 8..(j + 1) * 8];
        assert_eq!(pose(0), &rows[..8], "the start stays");
        let last = pose(s as usize - 1);
        for (a, want) in [0.4f32, 0.08, 0.16].iter().enumerate() {
            assert!((last[a] - want).abs() < 1e-6, "end position {last:?}");
        }
        assert!(quaternion(&last[3..7]).angle_to(&(turn * q0)) < 1e-5, "end orientation");
        assert_eq!(last[7], 1.0, "the gripper is the segment's");
        for j in 1..s as usize {
            let (p, q) = (pose(j - 1), pose(j));
            assert!(((q[1] - p[1]) - 0.02).abs() < 1e-6, "y step {j}");
            let step = quaternion(&q[3..7]) * quaternion(&p[3..7]).inverse();
            assert!((step.angle() - 0.1).abs() < 1e-5, "turn step {j}: {}", step.angle());
        }
        // both ends moved: the first waypoint is the new start, the last the new end
        let spin = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), -0.5);
        let t = (spin * q0).into_inner().coords;
        let start = Tensor::from_slice(&[-0.1f32, 0.05, 0.25, t[3] as f32, t[0] as f32, t[1] as f32, t[2] as f32, 0.0]).view([1, 8]);
        let out = float_rows(&retarget_segments(&seg, Some(&start), Some(&end)));
        let (first, last) = (&out[..8], &out[(s as usize - 1) * 8..]);
        for (a, (f, l)) in [(-0.1f32, 0.4f32), (0.05, 0.08), (0.25, 0.16)].iter().enumerate() {
            assert!((first[a] - f).abs() < 1e-6 && (last[a] - l).abs() < 1e-6, "ends {first:?} {last:?}");
        }
        assert!(quaternion(&first[3..7]).angle_to(&(spin * q0)) < 1e-5 && quaternion(&last[3..7]).angle_to(&(turn * q0)) < 1e-5);
    }

    #[test]
    fn proprio_noise_has_the_asked_spread_and_keeps_unit_quaternions() {
        let b = 4000;
        let row = [0.1f32, -0.2, 0.3, 0.0, 1.0, 0.0, 0.0, 0.7];
        let proprio = Tensor::from_slice(&row).view([1, 8]).repeat([b, 1]);
        let mut rng = Rng::new(3, 4);
        let out = perturb_poses(&proprio, &mut rng, 0.01, 3.0);
        let v = Vec::<f32>::try_from(out.view([-1])).unwrap();
        let (mut dx2, mut angle2) = (0.0, 0.0);
        for r in v.chunks(8) {
            dx2 += ((r[0] - row[0]) as f64).powi(2);
            let qn = r[3..7].iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
            assert!((qn - 1.0).abs() < 1e-5 && r[3] >= 0.0);
            assert_eq!(r[7], row[7]);
            // angle between the turned and the original orientation (original = (0, 1, 0, 0))
            let dot = (r[4] as f64).abs().min(1.0);
            angle2 += (2.0 * dot.acos()).to_degrees().powi(2);
        }
        let pos_std = (dx2 / b as f64).sqrt();
        let ang_rms = (angle2 / b as f64).sqrt();
        assert!((pos_std - 0.01).abs() < 0.001, "position std {pos_std}");
        assert!((ang_rms - 3.0).abs() < 0.3, "rotation angle rms {ang_rms}");
        let none = perturb_poses(&proprio, &mut rng, 0.0, 0.0);
        assert!(none.allclose(&proprio, 1e-6, 1e-6, false));
    }
}
