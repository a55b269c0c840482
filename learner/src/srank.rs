//! Effective rank (Kumar et al. 2021, thesis §3.3.1):
//! `srank_δ(Φ) = min{k : Σ_{i≤k} σ_i(Φ) / Σ_i σ_i(Φ) ≥ 1 − δ}`.

use nalgebra::DMatrix;

/// `srank_δ` of the row-major `n × d` matrix `phi`; 0 for an all-zero matrix.
pub fn srank(phi: &[f32], n: usize, d: usize, delta: f64) -> usize {
    let sigma = singular_values(phi, n, d);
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

/// σ(Φ), largest first, as the square roots of the eigenvalues of the smaller Gram matrix
/// (Φ Φᵀ or Φᵀ Φ): a symmetric eigenproblem of min(n, d)², cheaper than the SVD of the
/// critic's 256 × 1015 features, which runs on the learner's thread at every evaluation. Rounding
/// moves a σ by at most ~√(min(n, d)·ε)·σ_max, 2.4e-7 σ_max at 256 (ε of f64), far below
/// the share δ that srank resolves.
fn singular_values(phi: &[f32], n: usize, d: usize) -> Vec<f64> {
    let t = transposed(phi, n, d);
    let gram = if n <= d {
        t.transpose() * &t
    } else {
        &t * t.transpose()
    };
    let mut sigma: Vec<f64> = gram
        .symmetric_eigenvalues()
        .iter()
        .map(|&l| l.max(0.0).sqrt())
        .collect();
    sigma.sort_by(|a, b| b.total_cmp(a));
    sigma
}

/// Φᵀ in f64: the row-major `n × d` slice read as nalgebra's column-major `d × n`, no copy
/// beyond the conversion.
fn transposed(phi: &[f32], n: usize, d: usize) -> DMatrix<f64> {
    DMatrix::from_iterator(d, n, phi.iter().map(|&x| f64::from(x)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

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

    #[test]
    fn singular_values_match_the_svd() {
        // Wide (the critic's features: batch < width) and tall, with one direction 100× the rest
        // so the spectrum spans the range srank cuts through.
        let mut rng = StdRng::seed_from_u64(0);
        for (n, d) in [(48, 130), (130, 48)] {
            let phi: Vec<f32> = (0..n * d)
                .map(|i| {
                    let u: f32 = rng.random_range(-0.5..0.5);
                    if i % d == 0 { 100.0 * u } else { u }
                })
                .collect();
            // σ(Φᵀ) = σ(Φ).
            let mut svd: Vec<f64> = transposed(&phi, n, d)
                .singular_values()
                .iter()
                .copied()
                .collect();
            svd.sort_by(|a, b| b.total_cmp(a));
            let gram = singular_values(&phi, n, d);
            assert_eq!(gram.len(), svd.len());
            for (g, s) in gram.iter().zip(&svd) {
                assert!((g - s).abs() <= 1e-7 * svd[0], "{g} against the SVD's {s}");
            }
        }
    }
}
