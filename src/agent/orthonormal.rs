//! Orthonormal counterparts of an action (algorithm §2): `D - 1` unit vectors that, with `a/|a|`, form an
//! orthonormal basis of `R^D`, from a Householder reflection.

/// Below this norm an action has no direction, and the basis is `e_2 … e_D`.
pub const MIN_NORM: f64 = 1e-8;

/// Writes the `D - 1` orthonormal vectors of `a⊥` into `out` (row-major, `(D - 1) × D`).
///
/// The reflection `H = I - 2uuᵀ` with `u ∝ x + sign(x₁)e₁` (`x = a/|a|`) maps `x` to `∓e₁`; `H` is symmetric
/// and orthogonal, so its rows 2…D are orthonormal and orthogonal to `x`. Choosing the sign of `x₁` keeps
/// `|x + sign(x₁)e₁| ≥ 1`, so no cancellation can spoil the result. Computed in f64.
pub fn complement(a: &[f32], out: &mut [f32]) {
    let d = a.len();
    assert_eq!(out.len(), d.saturating_sub(1) * d, "output must hold (D-1)·D values");
    let norm = a.iter().map(|&v| (v as f64).powi(2)).sum::<f64>().sqrt();
    if !(norm >= MIN_NORM) {
        out.fill(0.0);
        for i in 1..d {
            out[(i - 1) * d + i] = 1.0;
        }
        return;
    }
    let mut u: Vec<f64> = a.iter().map(|&v| v as f64 / norm).collect();
    u[0] += if u[0] >= 0.0 { 1.0 } else { -1.0 };
    let uu: f64 = u.iter().map(|v| v * v).sum();
    for i in 1..d {
        let row = &mut out[(i - 1) * d..i * d];
        for (j, r) in row.iter_mut().enumerate() {
            let identity = if i == j { 1.0 } else { 0.0 };
            *r = (identity - 2.0 * u[i] * u[j] / uu) as f32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn check(a: &[f32]) {
        let d = a.len();
        let mut v = vec![0.0; (d - 1) * d];
        complement(a, &mut v);
        let dot = |x: &[f32], y: &[f32]| x.iter().zip(y).map(|(p, q)| *p as f64 * *q as f64).sum::<f64>();
        let an = dot(a, a).sqrt();
        for i in 0..d - 1 {
            let vi = &v[i * d..(i + 1) * d];
            assert!((dot(vi, vi) - 1.0).abs() < 1e-5, "|v{i}| != 1 for {a:?}");
            assert!(vi.iter().all(|c| c.abs() <= 1.0 + 1e-6), "component outside [-1, 1]");
            if an >= MIN_NORM {
                assert!(dot(a, vi).abs() / an.max(1.0) < 1e-5, "a·v{i} = {} for {a:?}", dot(a, vi));
            }
            for j in 0..i {
                let vj = &v[j * d..(j + 1) * d];
                assert!(dot(vi, vj).abs() < 1e-5, "v{i}·v{j} = {} for {a:?}", dot(vi, vj));
            }
        }
    }

    #[test]
    fn random_actions_get_orthonormal_complements() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for d in 2..=17 {
            for _ in 0..200 {
                let a: Vec<f32> = (0..d).map(|_| rng.random_range(-1.0..1.0)).collect();
                check(&a);
            }
        }
    }

    #[test]
    fn degenerate_actions() {
        check(&[1.0, 0.0, 0.0]); // already e1
        check(&[-1.0, 0.0, 0.0]); // -e1
        check(&[0.0, 0.0, 1.0]); // x1 = 0
        check(&[1.0, 1.0, 1.0, 1.0, 1.0, 1.0]); // the box corner
        check(&[1e-7, -1e-7]);
        check(&[1.0, 1e-30, -1e-30]);
        let mut v = vec![0.0; 6];
        complement(&[0.0, 0.0, 0.0], &mut v);
        assert_eq!(v, [0.0, 1.0, 0.0, 0.0, 0.0, 1.0], "e2, e3 for the zero action");
        complement(&[f32::NAN, 0.0, 0.0], &mut v);
        assert_eq!(v, [0.0, 1.0, 0.0, 0.0, 0.0, 1.0], "no direction for NaN either");
    }
}
