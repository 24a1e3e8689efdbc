//! The normalised action space `[-1, 1]^D` all networks work in (algorithm §1): `a_env = c + r·a`.

#[derive(Debug, Clone, PartialEq)]
pub struct ActionScale {
    centre: Vec<f64>,
    radius: Vec<f64>,
}

impl ActionScale {
    pub fn new(low: &[f64], high: &[f64]) -> ActionScale {
        assert_eq!(low.len(), high.len());
        ActionScale {
            centre: low.iter().zip(high).map(|(l, h)| (l + h) / 2.0).collect(),
            radius: low.iter().zip(high).map(|(l, h)| (h - l) / 2.0).collect(),
        }
    }

    pub fn dim(&self) -> usize {
        self.centre.len()
    }

    pub fn to_env(&self, a: &[f32]) -> Vec<f64> {
        a.iter().zip(self.centre.iter().zip(&self.radius)).map(|(&a, (c, r))| c + r * a as f64).collect()
    }

    /// The inverse map, clipped to `[-1, 1]` (an executed action outside the box is stored at its edge).
    pub fn to_normalised(&self, a: &[f64]) -> Vec<f32> {
        a.iter()
            .zip(self.centre.iter().zip(&self.radius))
            .map(|(&a, (c, r))| (((a - c) / r).clamp(-1.0, 1.0)) as f32)
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn maps_the_box_onto_the_unit_cube_and_back() {
        let s = ActionScale::new(&[-0.4, 0.0], &[0.4, 2.0]);
        assert_eq!(s.to_env(&[-1.0, -1.0]), vec![-0.4, 0.0]);
        assert_eq!(s.to_env(&[1.0, 1.0]), vec![0.4, 2.0]);
        assert_eq!(s.to_env(&[0.0, 0.0]), vec![0.0, 1.0]);
        let back = s.to_normalised(&[0.2, 1.5]);
        assert!((back[0] - 0.5).abs() < 1e-6 && (back[1] - 0.5).abs() < 1e-6);
        assert_eq!(s.to_normalised(&[9.0, -9.0]), vec![1.0, -1.0]);
    }
}
