//! Effective rank (Kumar et al. 2021, thesis §3.3.1):
//! `srank_δ(Φ) = min{k : Σ_{i≤k} σ_i(Φ) / Σ_i σ_i(Φ) ≥ 1 − δ}`.

use nalgebra::DMatrix;

/// `srank_δ` of the row-major `n × d` matrix `phi`; 0 for an all-zero matrix.
pub fn srank(phi: &[f32], n: usize, d: usize, delta: f64) -> usize {
    let m = DMatrix::from_row_slice(n, d, &phi.iter().map(|&x| f64::from(x)).collect::<Vec<_>>());
    let mut sigma: Vec<f64> = m.singular_values().iter().copied().collect();
    sigma.sort_by(|a, b| b.total_cmp(a));
    let total: f64 = sigma.iter().sum();
    if total <= 0.0 {
        return 0;
    }
    let mut acc = 0.0;
    for (k, s) in sigma.iter().enumerate() {
        acc += s;
        if acc / total >= 1.0 - delta {
            return k + 1;
        }
    }
    sigma.len()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn diagonal_matrix() {
        // σ = 3, 2, 1: cumulative shares 0.5, 0.833, 1.0.
        let mut phi = vec![0.0f32; 4 * 3];
        phi[0] = 3.0;
        phi[4] = 2.0;
        phi[8] = 1.0;
        assert_eq!(srank(&phi, 4, 3, 0.01), 3);
        assert_eq!(srank(&phi, 4, 3, 0.2), 2);
        assert_eq!(srank(&phi, 4, 3, 0.5), 1);
    }

    #[test]
    fn rank_one_and_rotated() {
        // u vᵀ has one non-zero singular value whatever u and v are.
        let (u, v) = ([1.0f32, -2.0, 0.5, 3.0, 1.5], [0.3f32, 0.7, -1.1]);
        let phi: Vec<f32> = u
            .iter()
            .flat_map(|a| v.iter().map(move |b| a * b))
            .collect();
        assert_eq!(srank(&phi, 5, 3, 0.01), 1);
        // A rotation of diag(1, 1) keeps both singular values.
        let (c, s) = (0.6f32, 0.8f32);
        assert_eq!(srank(&[c, -s, s, c], 2, 2, 0.01), 2);
        assert_eq!(srank(&[0.0; 6], 2, 3, 0.01), 0);
    }
}
