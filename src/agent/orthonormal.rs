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
    if norm.is_nan() || norm < MIN_NORM {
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

/// The counterparts of every row of `actions` (`n × D`, row-major): `n · (D - 1)` rows of `D`, each
/// action's `D - 1` in turn.
pub fn complements(actions: &[f32], d: usize) -> Vec<f32> {
    let k = d.saturating_sub(1);
    let mut basis = vec![0.0f32; actions.len() / d.max(1) * k * d];
    if k > 0 {
        for (row, out) in actions.chunks_exact(d).zip(basis.chunks_exact_mut(k * d)) {
            complement(row, out);
        }
    }
    basis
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

    #[test]
    fn a_batch_holds_each_rows_counterparts_in_turn() {
        let actions = [0.3f32, -0.4, 0.5, 0.0, 0.0, 0.0];
        let basis = complements(&actions, 3);
        assert_eq!(basis.len(), 2 * 2 * 3);
        for (row, got) in actions.chunks_exact(3).zip(basis.chunks_exact(6)) {
            let mut one = vec![0.0; 6];
            complement(row, &mut one);
            assert_eq!(got, one.as_slice());
        }
        assert!(complements(&[0.7, -0.2], 1).is_empty(), "a one-dimensional action has no counterpart");
    }
}
