//! Train-mode BatchNorm between a fused layer's GEMM and its σ, on the rows of one batch:
//! the statistics and the normalisation forward, and the closed-form input gradient backward
//! (burn's stock BatchNorm is a dozen tensor ops each way, each allocating its output).

/// Per column of `z` (`n × o`, row-major): the batch mean, the biased variance (what burn's
/// running statistics take) and `1 / √(σ² + ε)`; `z` becomes `ẑ = (z − μ) / √(σ² + ε)`.
pub(super) struct Stats {
    pub(super) mean: Vec<f32>,
    pub(super) var: Vec<f32>,
    pub(super) inv_std: Vec<f32>,
}

pub(super) fn normalize(z: &mut [f32], o: usize, eps: f64) -> Stats {
    let n = (z.len() / o.max(1)).max(1) as f32;
    let mut mean = vec![0.0f32; o];
    for row in z.chunks_exact(o) {
        mean.iter_mut().zip(row).for_each(|(m, v)| *m += v);
    }
    mean.iter_mut().for_each(|m| *m /= n);
    let mut var = vec![0.0f32; o];
    for row in z.chunks_exact(o) {
        for ((s, v), m) in var.iter_mut().zip(row).zip(&mean) {
            *s += (v - m) * (v - m);
        }
    }
    var.iter_mut().for_each(|s| *s /= n);
    let inv_std: Vec<f32> = var.iter().map(|&v| 1.0 / (v + eps as f32).sqrt()).collect();
    for row in z.chunks_exact_mut(o) {
        for ((v, m), k) in row.iter_mut().zip(&mean).zip(&inv_std) {
            *v = (*v - m) * k;
        }
    }
    Stats { mean, var, inv_std }
}

/// `u = γ ẑ + β`, row by row.
pub(super) fn affine(zhat: &[f32], gamma: &[f32], beta: &[f32]) -> Vec<f32> {
    let mut u = Vec::with_capacity(zhat.len());
    for row in zhat.chunks_exact(gamma.len()) {
        u.extend(row.iter().zip(gamma).zip(beta).map(|((z, g), b)| g * z + b));
    }
    u
}

/// From `du = ∂L/∂u`: `∂L/∂β = Σ du`, `∂L/∂γ = Σ du ⊙ ẑ`, and in place of `du`
/// `∂L/∂z = γ / √(σ² + ε) · (du − mean(du) − ẑ · mean(du ⊙ ẑ))` (Ioffe & Szegedy 2015).
pub(super) fn backward(
    du: &mut [f32],
    zhat: &[f32],
    gamma: &[f32],
    inv_std: &[f32],
) -> [Vec<f32>; 2] {
    let o = gamma.len();
    let n = (du.len() / o.max(1)).max(1) as f32;
    let (mut dbeta, mut dgamma) = (vec![0.0f32; o], vec![0.0f32; o]);
    for (d, z) in du.chunks_exact(o).zip(zhat.chunks_exact(o)) {
        for j in 0..o {
            dbeta[j] += d[j];
            dgamma[j] += d[j] * z[j];
        }
    }
    let scale: Vec<f32> = gamma.iter().zip(inv_std).map(|(g, k)| g * k).collect();
    for (d, z) in du.chunks_exact_mut(o).zip(zhat.chunks_exact(o)) {
        for j in 0..o {
            d[j] = scale[j] * (d[j] - dbeta[j] / n - z[j] * dgamma[j] / n);
        }
    }
    [dgamma, dbeta]
}
