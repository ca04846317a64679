//! 2D-to-3D lifting (MODEL.md, scene encoder): every pixel unprojected with its depth,
//! intrinsics and camera pose, and each token placed at the mean of its valid pixels.

use tch::{Device, Kind, Tensor};

/// Fine tokens are at stride 2 (MODEL.md, scene encoder 1); coarse tokens at
/// `Config::coarse_stride`.
pub const FINE_STRIDE: i64 = 2;

/// World xyz of every pixel, (N, H, W, 3), and its validity (N, H, W), for depth (N, H, W),
/// intrinsics (N, 3, 3) and camera-to-world (N, 4, 4); pixel centres at +0.5 (the same
/// model as geometry::unproject_depth, batched on tensors).
pub fn unproject(depth: &Tensor, intrinsics: &Tensor, camera_to_world: &Tensor) -> (Tensor, Tensor) {
    let s = depth.size();
    let (h, w) = (s[1], s[2]);
    let opts = (Kind::Float, depth.device());
    let d = depth.to_kind(Kind::Float);
    let k = intrinsics.to_kind(Kind::Float);
    let (fx, fy, cx, cy) = (k.select(1, 0).select(1, 0), k.select(1, 1).select(1, 1), k.select(1, 0).select(1, 2), k.select(1, 1).select(1, 2));
    let u = (Tensor::arange(w, opts) + 0.5).view([1, 1, w]);
    let v = (Tensor::arange(h, opts) + 0.5).view([1, h, 1]);
    let x = (u - cx.view([-1, 1, 1])) / fx.view([-1, 1, 1]) * &d;
    let y = (v - cy.view([-1, 1, 1])) / fy.view([-1, 1, 1]) * &d;
    let cam = Tensor::stack(&[x, y, d.shallow_clone()], -1); // (N, H, W, 3)
    let t = camera_to_world.to_kind(Kind::Float);
    let r = t.narrow(1, 0, 3).narrow(2, 0, 3); // (N, 3, 3)
    let trans = t.narrow(1, 0, 3).select(2, 3); // (N, 3)
    let world = cam.view([s[0], h * w, 3]).matmul(&r.transpose(1, 2)) + trans.unsqueeze(1);
    (world.view([s[0], h, w, 3]), d.gt(0.0))
}

/// Mean world xyz of the depth-valid pixels each stride x stride token covers: (N, h, w, 3)
/// and whether it covers any (N, h, w).
pub fn lift(xyz: &Tensor, valid: &Tensor, stride: i64) -> (Tensor, Tensor) {
    let v = valid.to_kind(Kind::Float).unsqueeze(1); // (N, 1, H, W)
    let p = xyz.permute([0, 3, 1, 2]) * &v; // (N, 3, H, W)
    let pool = |t: &Tensor| t.avg_pool2d([stride, stride], [stride, stride], [0, 0], false, true, None);
    let count = pool(&v); // fraction of valid pixels
    let mean = pool(&p) / count.clamp_min(1e-9);
    (mean.permute([0, 2, 3, 1]), count.squeeze_dim(1).gt(0.0))
}

/// Where each coarse and fine token is in the world (the mean of its valid pixels) and
/// whether any depth return backs it. A function of depth, intrinsics and camera pose
/// only, so training computes it once per sample (`TrainSet`), inference once per call.
pub struct LiftedPoints {
    pub coarse_xyz: Tensor,   // (B, Nc, 3)
    pub coarse_valid: Tensor, // (B, Nc) bool
    pub fine_xyz: Tensor,     // (B, Nf, 3)
    pub fine_valid: Tensor,   // (B, Nf) bool
}

impl LiftedPoints {
    /// Lift a batch: depth (B, C, H, W), intrinsics (B, C, 3, 3), camera_to_world (B, C, 4, 4),
    /// coarse tokens at `coarse_stride` pixels.
    pub fn of(depth: &Tensor, intrinsics: &Tensor, camera_to_world: &Tensor, coarse_stride: i64) -> LiftedPoints {
        let s = depth.size();
        let (b, c, h, w) = (s[0], s[1], s[2], s[3]);
        let (xyz, valid) = unproject(&depth.view([b * c, h, w]), &intrinsics.view([b * c, 3, 3]), &camera_to_world.view([b * c, 4, 4]));
        let tokens = |stride: i64| {
            let (lx, lv) = lift(&xyz, &valid, stride);
            let n = c * (h / stride) * (w / stride);
            (lx.reshape([b, n, 3]), lv.reshape([b, n]))
        };
        let (coarse_xyz, coarse_valid) = tokens(coarse_stride);
        let (fine_xyz, fine_valid) = tokens(FINE_STRIDE);
        LiftedPoints { coarse_xyz, coarse_valid, fine_xyz, fine_valid }
    }

    /// The rows `idx` (a batch of samples out of a cached set).
    pub fn index_select(&self, idx: &Tensor) -> LiftedPoints {
        let pick = |t: &Tensor| t.index_select(0, idx);
        LiftedPoints { coarse_xyz: pick(&self.coarse_xyz), coarse_valid: pick(&self.coarse_valid), fine_xyz: pick(&self.fine_xyz), fine_valid: pick(&self.fine_valid) }
    }

    /// Rows of several batches, in order.
    pub fn cat(parts: &[LiftedPoints]) -> LiftedPoints {
        let cat = |f: &dyn Fn(&LiftedPoints) -> &Tensor| Tensor::cat(&parts.iter().map(f).collect::<Vec<_>>(), 0);
        LiftedPoints { coarse_xyz: cat(&|p| &p.coarse_xyz), coarse_valid: cat(&|p| &p.coarse_valid), fine_xyz: cat(&|p| &p.fine_xyz), fine_valid: cat(&|p| &p.fine_valid) }
    }

    pub fn to_device(&self, device: Device) -> LiftedPoints {
        let d = |t: &Tensor| t.to_device(device);
        LiftedPoints { coarse_xyz: d(&self.coarse_xyz), coarse_valid: d(&self.coarse_valid), fine_xyz: d(&self.fine_xyz), fine_valid: d(&self.fine_valid) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::max_abs;
    use crate::geometry::{Intrinsics, Pose};

    #[test]
    fn lifting_a_batch_equals_lifting_its_samples_one_by_one() {
        let (b, c, h, w) = (3, 2, 16, 16);
        let depth = (Tensor::rand([b, c, h, w], (Kind::Float, Device::Cpu)) + 0.5) * Tensor::rand([b, c, h, w], (Kind::Float, Device::Cpu)).gt(0.1);
        let k = Tensor::from_slice(&[12.0f32, 0.0, 8.0, 0.0, 12.0, 8.0, 0.0, 0.0, 1.0]).view([1, 1, 3, 3]).repeat([b, c, 1, 1]);
        let pose = crate::geometry::Pose::from_parts("p", [0.1, -0.2, 0.8], [0.9, 0.1, -0.3, 0.2]).unwrap().to_matrix();
        let m: Vec<f32> = (0..4).flat_map(|r| (0..4).map(move |col| pose[(r, col)] as f32)).collect();
        let t = Tensor::from_slice(&m).view([1, 1, 4, 4]).repeat([b, c, 1, 1]);
        let whole = LiftedPoints::of(&depth, &k, &t, 8);
        let singles: Vec<LiftedPoints> = (0..b).map(|i| LiftedPoints::of(&depth.narrow(0, i, 1), &k.narrow(0, i, 1), &t.narrow(0, i, 1), 8)).collect();
        let cat = LiftedPoints::cat(&singles);
        let picked = cat.index_select(&Tensor::from_slice(&[2i64, 0]));
        for (a, b) in [(&whole.coarse_xyz, &cat.coarse_xyz), (&whole.fine_xyz, &cat.fine_xyz)] {
            assert!(max_abs(&(a - b)) < 1e-6);
        }
        assert!(bool::try_from(whole.fine_valid.eq_tensor(&cat.fine_valid).all()).unwrap());
        assert!(max_abs(&(picked.fine_xyz.select(0, 0) - whole.fine_xyz.select(0, 2))) < 1e-6);
        assert_eq!(whole.fine_xyz.size(), vec![b, c * (h / 2) * (w / 2), 3]);
    }

    #[test]
    fn batched_unprojection_matches_geometry_and_lifting_averages_valid_pixels() {
        let (h, w) = (8usize, 12usize);
        let depth: Vec<f32> = (0..h * w).map(|i| if i % 5 == 0 { 0.0 } else { 0.5 + 0.01 * i as f32 }).collect();
        let k = Intrinsics { fx: 10.0, fy: 11.0, cx: 6.0, cy: 4.2 };
        let pose = Pose::from_parts("p", [0.1, -0.2, 0.8], [0.9, 0.1, -0.3, 0.2]).unwrap();
        let (points, valid) = crate::geometry::unproject_depth(&depth, h, w, &k, &pose);
        let km = Tensor::from_slice(&[10.0f32, 0.0, 6.0, 0.0, 11.0, 4.2, 0.0, 0.0, 1.0]).view([1, 3, 3]);
        let m = pose.to_matrix();
        let tm: Vec<f32> = (0..4).flat_map(|r| (0..4).map(move |c| m[(r, c)] as f32)).collect();
        let d = Tensor::from_slice(&depth).view([1, h as i64, w as i64]);
        let (xyz, v) = unproject(&d, &km, &Tensor::from_slice(&tm).view([1, 4, 4]));
        let flat = Vec::<f32>::try_from(xyz.flatten(0, -1)).unwrap();
        let vflat = Vec::<bool>::try_from(v.flatten(0, -1)).unwrap();
        for i in 0..h * w {
            assert_eq!(vflat[i], valid[i]);
            if valid[i] {
                for a in 0..3 {
                    assert!((flat[i * 3 + a] - points[i][a]).abs() < 1e-5);
                }
            }
        }
        let (mean, any) = lift(&xyz, &v, 4);
        assert_eq!(mean.size(), vec![1, 2, 3, 3]);
        // token (0, 0) covers rows 0..4, cols 0..4
        let mut acc = [0.0f64; 3];
        let mut n = 0.0;
        for r in 0..4 {
            for c in 0..4 {
                let i = r * w + c;
                if valid[i] {
                    n += 1.0;
                    for a in 0..3 {
                        acc[a] += points[i][a] as f64;
                    }
                }
            }
        }
        for a in 0..3 {
            assert!((mean.double_value(&[0, 0, 0, a as i64]) - acc[a] / n).abs() < 1e-5);
        }
        assert!(bool::try_from(any.all()).unwrap());
    }
}
