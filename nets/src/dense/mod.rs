//! The dense layer of every network here, `y = σ(x W + b)`, as one fused op on the CPU.
//!
//! burn's `Linear` and an activation are three tensor ops forward (matmul, bias add, σ) and more
//! backward, each allocating, zero-filling and copying its output; at the thesis' widths those
//! passes cost as much as the GEMMs. On the CPU (`Flex`) backend, [`dense`] is one GEMM that
//! starts from the bias, with σ applied in the same pass; its backward pass runs only the GEMMs
//! its tracked inputs need (`d = dy ⊙ σ'`, `dW = xᵀ d`, `db = Σ_rows d`, `dx = d Wᵀ`) straight on
//! the operands' strides, and splits the large ones over the calling rayon pool's threads.
//! [`dense_bn`] is the same layer with train-mode BatchNorm between the GEMM and σ (OFENet's
//! layers in the MuJoCo preset), forward and backward in one op each. Other devices (the GPU)
//! keep burn's stock ops.
//!
//! Here: the public ops and the backend trait; `act` (σ, σ' and the vectorisable `exp`),
//! `norm` (BatchNorm's statistics and backward), `matmul` (strided operands, the column-split
//! GEMM), `cpu` (the `Flex` kernels), `autodiff` (the backward steps), `tests` (against burn's
//! stock layers).

mod act;
mod autodiff;
mod cpu;
mod matmul;
mod norm;
#[cfg(test)]
mod tests;

use crate::Activation;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Backend, Dispatch, backend_extension};
use burn::nn::{BatchNorm, Linear};
use burn::tensor::{Device, Tensor};

pub use act::Act;
pub use matmul::{PARALLEL_MACS, multiply_adds};

/// The backend ops of [`dense`]; the backward helpers are what the `Autodiff` implementation
/// calls on the backend it wraps.
#[backend_extension(Flex, Autodiff)]
pub trait DenseBackend: Backend {
    /// `σ(x W + b)` for `x: n × i`, `W: i × o`, `b: o`.
    fn dense(
        x: FloatTensor<Self>,
        w: FloatTensor<Self>,
        b: FloatTensor<Self>,
        act: Act,
    ) -> FloatTensor<Self>;
    /// `σ(z)`, a new tensor (σ alone, for layers with BatchNorm between the GEMM and σ).
    fn dense_activate(z: FloatTensor<Self>, act: Act) -> FloatTensor<Self>;
    /// Train-mode `σ(γ ẑ + β)`, `ẑ` the batch-normalised `x W + b` (`γ`, `β`: `o`). Returns
    /// `y`, what σ' needs, `ẑ`, and the batch statistics `[mean; var; 1/√(var + ε)]` (`3 × o`,
    /// the variance biased, as burn's running statistics take it).
    #[allow(clippy::type_complexity)]
    fn dense_bn(
        x: FloatTensor<Self>,
        w: FloatTensor<Self>,
        b: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        act: Act,
        epsilon: f64,
    ) -> (
        FloatTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
    );
    /// From `dy` and what [`DenseBackend::dense_bn`] returned: `(∂L/∂z, ∂L/∂γ, ∂L/∂β)`.
    fn dense_bn_grad(
        kept: FloatTensor<Self>,
        zhat: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        stats: FloatTensor<Self>,
        dy: FloatTensor<Self>,
        act: Act,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
    /// `dy ⊙ σ'` from what the forward pass kept (see `Act::grad`).
    fn dense_act_grad(
        kept: FloatTensor<Self>,
        dy: FloatTensor<Self>,
        act: Act,
    ) -> FloatTensor<Self>;
    /// `xᵀ d`.
    fn dense_grad_weight(x: FloatTensor<Self>, d: FloatTensor<Self>) -> FloatTensor<Self>;
    /// `Σ_rows d`.
    fn dense_grad_bias(d: FloatTensor<Self>) -> FloatTensor<Self>;
    /// `d Wᵀ`.
    fn dense_grad_input(d: FloatTensor<Self>, w: FloatTensor<Self>) -> FloatTensor<Self>;
}

/// Whether `x` lives where the fused kernels run.
fn fused(x: &Tensor<2>) -> bool {
    if cfg!(feature = "gpu") {
        let d = x.device();
        d == Device::flex() || d == Device::flex().autodiff()
    } else {
        true
    }
}

/// `layer`'s weight and bias (zeros where it has none).
fn weights(layer: &Linear, x: &Tensor<2>) -> (Tensor<2>, Tensor<1>) {
    let w = layer.weight.val();
    let b = match &layer.bias {
        Some(b) => b.val(),
        None => Tensor::zeros([w.dims()[1]], &x.device()),
    };
    (w, b)
}

/// `σ(x W + b)` through `layer` (`act = None`: the affine map alone).
pub fn dense(x: Tensor<2>, layer: &Linear, act: Option<Activation>) -> Tensor<2> {
    if !fused(&x) {
        let y = layer.forward(x);
        return match act {
            Some(a) => a.apply(y),
            None => y,
        };
    }
    let (w, b) = weights(layer, &x);
    let act = act.map_or(Act::Identity, Act::from);
    Tensor::from_dispatch(Dispatch::dense(
        x.into_dispatch(),
        w.into_dispatch(),
        b.into_dispatch(),
        act,
    ))
}

/// `σ(x)` for a `batch × features` tensor, by the same kernels as [`dense`].
pub fn activate(x: Tensor<2>, act: Activation) -> Tensor<2> {
    match fused(&x) {
        true => Tensor::from_dispatch(Dispatch::dense_activate(x.into_dispatch(), act.into())),
        false => act.apply(x),
    }
}

/// Train-mode `σ(BN(x W + b))` through `layer` and `bn`: one op forward and one backward in
/// place of burn's `Linear`, `BatchNorm` and σ. Returns `y` and the batch's mean and biased
/// variance of `x W + b`, for the caller to fold into `bn`'s running statistics.
pub fn dense_bn(
    x: Tensor<2>,
    layer: &Linear,
    bn: &BatchNorm,
    act: Activation,
) -> (Tensor<2>, Tensor<1>, Tensor<1>) {
    let (gamma, beta) = (bn.gamma.val(), bn.beta.val());
    if !fused(&x) {
        let r = burn::tensor::module::batch_norm_train(layer.forward(x), gamma, beta, bn.epsilon);
        return (act.apply(r.output), r.mean, r.variance);
    }
    let (w, b) = weights(layer, &x);
    let o = w.dims()[1];
    let (y, _, _, stats) = Dispatch::dense_bn(
        x.into_dispatch(),
        w.into_dispatch(),
        b.into_dispatch(),
        gamma.into_dispatch(),
        beta.into_dispatch(),
        act.into(),
        bn.epsilon,
    );
    let stats = Tensor::<2>::from_dispatch(stats);
    let row = |i: usize| stats.clone().slice([i..i + 1, 0..o]).reshape([o]);
    (Tensor::from_dispatch(y), row(0), row(1))
}
