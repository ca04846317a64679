//! The workspace box: where keyposes may lie, from the demos' positions.

/// Workspace box (m, world frame): min/max of the demo positions + a margin, stored in the
/// checkpoint so evaluation cannot use other bounds than training.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Workspace {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

impl Workspace {
    pub const MARGIN: f64 = 0.04;

    /// The box around these positions, widened by `MARGIN`.
    pub fn around(positions: impl IntoIterator<Item = [f64; 3]>) -> Option<Workspace> {
        let mut it = positions.into_iter().peekable();
        it.peek()?;
        let (mut min, mut max) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for p in it {
            for a in 0..3 {
                min[a] = min[a].min(p[a]);
                max[a] = max[a].max(p[a]);
            }
        }
        Some(Workspace { min: min.map(|v| v - Self::MARGIN), max: max.map(|v| v + Self::MARGIN) })
    }

    /// Bounds a network can be built for: finite, min below max by at least 1 mm per axis
    /// and at most `MAX_EXTENT` m.
    pub fn validate(&self) -> Result<(), String> {
        let ok = (0..3).all(|a| {
            let extent = self.max[a] - self.min[a];
            self.min[a].is_finite() && self.max[a].is_finite() && (1e-3..=Self::MAX_EXTENT).contains(&extent)
        });
        if ok {
            Ok(())
        } else {
            Err(format!(
                "min {:?} / max {:?}: each axis needs finite bounds with min below max by 1 mm to {} m",
                self.min,
                self.max,
                Self::MAX_EXTENT
            ))
        }
    }

    pub const MAX_EXTENT: f64 = 100.0;

    pub fn contains(&self, p: [f64; 3]) -> bool {
        (0..3).all(|a| p[a] >= self.min[a] && p[a] <= self.max[a])
    }
}
