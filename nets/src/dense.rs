//! The dense layer of every network here, `y = σ(x W + b)`, as one fused op on the CPU.
//!
//! burn's `Linear` and an activation are three tensor ops forward (matmul, bias add, σ) and more
//! backward, each allocating, zero-filling and copying its output; at the thesis' widths those
//! passes cost as much as the GEMMs. On the CPU (`Flex`) backend, [`dense`] is one GEMM that
//! starts from the bias, with σ applied in the same pass; its backward pass runs only the GEMMs
//! its tracked inputs need (`d = dy ⊙ σ'`, `dW = xᵀ d`, `db = Σ_rows d`, `dx = d Wᵀ`) straight on
//! the operands' strides, and splits the large ones over the calling rayon pool's threads.
//! Other devices (the GPU) keep burn's stock ops.

use crate::Activation;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, AutodiffBackend, Backend, Dispatch, Flex, backend_extension};
use burn::nn::Linear;
use burn::tensor::{Device, Tensor, TensorData};
use rayon::prelude::*;

/// σ of a fused layer; `Identity` for output heads and for layers followed by BatchNorm.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Act {
    Identity,
    Relu,
    Tanh,
    LeakyRelu,
    Swish,
    Selu,
}

impl From<Activation> for Act {
    fn from(a: Activation) -> Self {
        match a {
            Activation::Relu => Self::Relu,
            Activation::Tanh => Self::Tanh,
            Activation::LeakyRelu => Self::LeakyRelu,
            Activation::Swish => Self::Swish,
            Activation::Selu => Self::Selu,
        }
    }
}

// burn's constants (`activation::leaky_relu(x, 0.01)`, `activation::selu`).
const LEAKY_SLOPE: f32 = 0.01;
const SELU_ALPHA: f32 = 1.673_263_2;
const SELU_SCALE: f32 = 1.050_701;

impl Act {
    /// Swish's derivative needs the pre-activation `z`; every other σ' is a function of `y`.
    fn keeps_pre_activation(self) -> bool {
        self == Self::Swish
    }

    fn apply(self, z: &mut [f32]) {
        // Branch-free selects so the loops vectorise; `v < 0` (not `max`) lets NaN through, as
        // in PyTorch.
        let each = |z: &mut [f32], f: fn(f32) -> f32| z.iter_mut().for_each(|v| *v = f(*v));
        match self {
            Self::Identity => {}
            Self::Relu => each(z, |v| if v < 0.0 { 0.0 } else { v }),
            Self::Tanh => each(z, f32::tanh),
            Self::LeakyRelu => each(z, |v| if v < 0.0 { v * LEAKY_SLOPE } else { v }),
            Self::Swish => each(z, |v| v / (1.0 + exp(-v))),
            Self::Selu => each(z, |v| match v >= 0.0 {
                true => SELU_SCALE * v,
                false => SELU_SCALE * SELU_ALPHA * v.exp_m1(),
            }),
        }
    }

    /// `dy ← dy ⊙ σ'`, from `kept` = `z` for Swish, `y` otherwise.
    fn grad(self, kept: &[f32], dy: &mut [f32]) {
        let each = |dy: &mut [f32], f: fn(f32) -> f32| {
            dy.iter_mut().zip(kept).for_each(|(g, &k)| *g *= f(k));
        };
        match self {
            Self::Identity => {}
            Self::Relu => each(dy, |y| if y > 0.0 { 1.0 } else { 0.0 }),
            Self::Tanh => each(dy, |y| 1.0 - y * y),
            Self::LeakyRelu => each(dy, |y| if y > 0.0 { 1.0 } else { LEAKY_SLOPE }),
            // σ(z) + z σ(z) (1 − σ(z)).
            Self::Swish => each(dy, |z| {
                let s = 1.0 / (1.0 + exp(-z));
                s + z * s * (1.0 - s)
            }),
            // For z < 0, λα eᶻ = y + λα.
            Self::Selu => each(dy, |y| match y > 0.0 {
                true => SELU_SCALE,
                false => y + SELU_SCALE * SELU_ALPHA,
            }),
        }
    }
}

/// `eˣ` to about 2 ulp, branch-free so that the activation loops vectorise (the scalar libm call
/// was a tenth of an update's time in OFENet's Swish layers): `eˣ = 2ᵏ · eʳ` with
/// `k = round(x / ln 2)`, `r = x − k ln 2` split in two parts (Cody–Waite), and `eʳ` by its
/// degree-6 Taylor polynomial on `|r| ≤ ln 2 / 2`. NaN stays NaN; the result saturates at
/// `e^±88`.
fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Adding 1.5 · 2²³ rounds to the nearest integer without a rounding instruction (SSE2 has
    // none) and leaves that integer in the low mantissa bits, so `k` needs no float-to-int
    // conversion (whose saturating `as` would not vectorise).
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let shifted = x * LOG2E + ROUND;
    let k = shifted - ROUND;
    let k_bits = shifted.to_bits().wrapping_sub(ROUND.to_bits());
    let r = x - k * LN2_HI - k * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    f32::from_bits(k_bits.wrapping_add(127) << 23) * p
}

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

/// A tensor whose storage is exactly its elements, row-major.
fn packed(t: FlexTensor) -> FlexTensor {
    let exact = t.layout().start_offset() == 0
        && t.as_slice::<f32>()
            .is_some_and(|s| s.len() * 4 == t.bytes().len());
    if exact { t } else { t.to_contiguous() }
}

/// A 2-d tensor a GEMM can read as it lies: any non-negative strides and offset (a column
/// slice of a DenseNet gradient, a transposed view); anything else is copied once.
fn strided(t: FlexTensor) -> FlexTensor {
    let layout = t.layout();
    let readable = layout.num_dims() == 2 && layout.strides().iter().all(|&s| s >= 0);
    if readable { t } else { t.to_contiguous() }
}

fn values(t: &FlexTensor) -> &[f32] {
    t.as_slice::<f32>().expect("dense layers compute in f32")
}

fn dims2(t: &FlexTensor) -> [usize; 2] {
    match t.layout().shape().dims::<2>() {
        [r, c] => [r, c],
    }
}

fn from_vec(v: Vec<f32>, shape: [usize; 2]) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(v, shape))
}

/// A `rows × cols` matrix operand: element `(r, c)` is `data[r * rs + c * cs]`.
struct Mat<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    rs: isize,
    cs: isize,
}

impl<'a> Mat<'a> {
    /// A [`strided`] 2-d tensor, or its transpose (by strides, without moving it).
    fn of(t: &'a FlexTensor, transposed: bool) -> Self {
        let [r, c] = dims2(t);
        let layout = t.layout();
        let data = &t.storage::<f32>()[layout.start_offset()..];
        let (rs, cs) = (layout.strides()[0], layout.strides()[1]);
        match transposed {
            false => Self {
                data,
                rows: r,
                cols: c,
                rs,
                cs,
            },
            true => Self {
                data,
                rows: c,
                cols: r,
                rs: cs,
                cs: rs,
            },
        }
    }

    /// Offset of the last element (0 for an empty matrix).
    fn span(&self) -> usize {
        self.rows.saturating_sub(1) * self.rs as usize
            + self.cols.saturating_sub(1) * self.cs as usize
    }
}

/// GEMMs with at least this many multiply-adds are split over the current rayon pool: below
/// it, waking the other threads costs more than they save (measured on 2 cores: 256×256×256
/// gains 30 %, 256×1024×12 loses 40 %).
pub const PARALLEL_MACS: usize = 1 << 23;
/// Narrowest column block a thread gets.
const MIN_BLOCK_COLS: usize = 64;

/// `dst` shared by the threads of [`gemm`], each writing its own columns.
#[derive(Clone, Copy)]
struct Columns(*mut f32);
// SAFETY: the blocks of `gemm` write disjoint column ranges of one buffer.
unsafe impl Send for Columns {}
unsafe impl Sync for Columns {}

impl Columns {
    fn at(self, col: usize) -> *mut f32 {
        self.0.wrapping_add(col)
    }
}

/// `dst (row-major) = [dst +] lhs · rhs`.
///
/// Large products are split by columns of `dst`, one serial `gemm` call per thread, rather than
/// left to `gemm`'s own threading: that packs a row-major operand on one thread before the
/// parallel part (`dx = d Wᵀ` ran 1.5× slower than `y = x W` on 2 threads), while a column block
/// packs only its own slice of the operand.
fn gemm(dst: &mut [f32], accumulate: bool, lhs: Mat, rhs: Mat) {
    let (m, n, k) = (lhs.rows, rhs.cols, lhs.cols);
    assert!(
        rhs.rows == k && dst.len() == m * n,
        "dense: {m}×{k} · {}×{n} into {} values",
        rhs.rows,
        dst.len()
    );
    assert!(
        (m * k == 0 || lhs.span() < lhs.data.len()) && (k * n == 0 || rhs.span() < rhs.data.len()),
        "dense: operand smaller than its shape"
    );
    let blocks = match m * n * k >= PARALLEL_MACS {
        true => rayon::current_num_threads().min(n / MIN_BLOCK_COLS).max(1),
        false => 1,
    };
    let width = n.div_ceil(blocks);
    let out = Columns(dst.as_mut_ptr());
    let block = |j0: usize| {
        let w = width.min(n.saturating_sub(j0));
        if w == 0 {
            return;
        }
        // SAFETY: the asserts above keep every element gemm reads inside `lhs` and `rhs` and
        // every element it writes inside `dst` (columns `j0..j0 + w` of its `m` rows); blocks
        // write disjoint columns, and `dst` is borrowed mutably so nothing else aliases it.
        unsafe {
            gemm::gemm(
                m,
                w,
                k,
                out.at(j0),
                1,
                n as isize,
                accumulate,
                lhs.data.as_ptr(),
                lhs.cs,
                lhs.rs,
                rhs.data.as_ptr().add(j0 * rhs.cs as usize),
                rhs.cs,
                rhs.rs,
                1.0,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::None,
            );
        }
    };
    match blocks {
        1 => block(0),
        _ => (0..blocks).into_par_iter().for_each(|b| block(b * width)),
    }
}

impl DenseBackend for Flex {
    fn dense(x: FlexTensor, w: FlexTensor, b: FlexTensor, act: Act) -> FlexTensor {
        let (x, w, b) = (strided(x), strided(w), packed(b));
        let ([n, i], [wi, o]) = (dims2(&x), dims2(&w));
        assert!(
            wi == i && values(&b).len() == o,
            "dense: input {n}×{i}, weight {wi}×{o}, bias {}",
            values(&b).len()
        );
        let mut y = Vec::with_capacity(n * o);
        for _ in 0..n {
            y.extend_from_slice(values(&b));
        }
        gemm(&mut y, true, Mat::of(&x, false), Mat::of(&w, false));
        act.apply(&mut y);
        from_vec(y, [n, o])
    }

    fn dense_activate(z: FlexTensor, act: Act) -> FlexTensor {
        let z = packed(z);
        let mut y = values(&z).to_vec();
        act.apply(&mut y);
        from_vec(y, dims2(&z))
    }

    fn dense_act_grad(kept: FlexTensor, dy: FlexTensor, act: Act) -> FlexTensor {
        if act == Act::Identity {
            return dy;
        }
        let (kept, mut dy) = (packed(kept), packed(dy));
        assert_eq!(
            kept.layout().shape(),
            dy.layout().shape(),
            "dense: σ' shape"
        );
        act.grad(values(&kept), dy.storage_mut::<f32>());
        dy
    }

    fn dense_grad_weight(x: FlexTensor, d: FlexTensor) -> FlexTensor {
        product(x, true, d, false)
    }

    fn dense_grad_bias(d: FlexTensor) -> FlexTensor {
        let d = packed(d);
        let [_, o] = dims2(&d);
        let mut db = vec![0.0; o];
        for row in values(&d).chunks_exact(o.max(1)) {
            db.iter_mut().zip(row).for_each(|(s, v)| *s += v);
        }
        FlexTensor::from_data(TensorData::new(db, [o]))
    }

    fn dense_grad_input(d: FlexTensor, w: FlexTensor) -> FlexTensor {
        product(d, false, w, true)
    }
}

/// `op(a) · op(b)` as a new tensor, `op` the transpose where asked.
fn product(a: FlexTensor, a_transposed: bool, b: FlexTensor, b_transposed: bool) -> FlexTensor {
    let (a, b) = (strided(a), strided(b));
    let (a, b) = (Mat::of(&a, a_transposed), Mat::of(&b, b_transposed));
    let shape = [a.rows, b.cols];
    let mut out = vec![0.0; a.rows * b.cols];
    gemm(&mut out, false, a, b);
    from_vec(out, shape)
}

#[derive(Debug)]
struct DenseStep;

impl<B: DenseBackend> Backward<B, 3> for DenseStep {
    /// `x`, `W`, what σ' needs, σ.
    type State = (FloatTensor<B>, FloatTensor<B>, FloatTensor<B>, Act);

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let (x, w, kept, act) = ops.state;
        let [node_x, node_w, node_b] = ops.parents;
        let d = B::dense_act_grad(kept, grads.consume::<B>(&ops.node), act);
        if let Some(node) = node_w {
            grads.register::<B>(node.id, B::dense_grad_weight(x, d.clone()));
        }
        if let Some(node) = node_b {
            grads.register::<B>(node.id, B::dense_grad_bias(d.clone()));
        }
        if let Some(node) = node_x {
            grads.register::<B>(node.id, B::dense_grad_input(d, w));
        }
    }
}

#[derive(Debug)]
struct ActStep;

impl<B: DenseBackend> Backward<B, 1> for ActStep {
    /// What σ' needs, σ.
    type State = (FloatTensor<B>, Act);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let (kept, act) = ops.state;
        let [node] = ops.parents;
        let dy = grads.consume::<B>(&ops.node);
        if let Some(node) = node {
            grads.register::<B>(node.id, B::dense_act_grad(kept, dy, act));
        }
    }
}

/// Differentiable [`DenseBackend::dense`] and [`DenseBackend::dense_activate`]; the helpers are not differentiated again (their
/// outputs are untracked).
impl<B: DenseBackend, C: CheckpointStrategy> DenseBackend for Autodiff<B, C> {
    fn dense(
        x: FloatTensor<Self>,
        w: FloatTensor<Self>,
        b: FloatTensor<Self>,
        act: Act,
    ) -> FloatTensor<Self> {
        let prep = DenseStep
            .prepare::<C>([x.node(), w.node(), b.node()])
            .compute_bound()
            .stateful();
        let (x, w, b) = (x.into_primitive(), w.into_primitive(), b.into_primitive());
        match prep {
            OpsKind::Tracked(prep) => {
                let (y, kept) = match act.keeps_pre_activation() {
                    true => {
                        let z = B::dense(x.clone(), w.clone(), b, Act::Identity);
                        (B::dense_activate(z.clone(), act), z)
                    }
                    false => {
                        let y = B::dense(x.clone(), w.clone(), b, act);
                        (y.clone(), y)
                    }
                };
                prep.finish((x, w, kept, act), y)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::dense(x, w, b, act)),
        }
    }

    fn dense_activate(z: FloatTensor<Self>, act: Act) -> FloatTensor<Self> {
        let prep = ActStep.prepare::<C>([z.node()]).compute_bound().stateful();
        let z = z.into_primitive();
        match prep {
            OpsKind::Tracked(prep) => {
                let y = B::dense_activate(z.clone(), act);
                let kept = if act.keeps_pre_activation() {
                    z
                } else {
                    y.clone()
                };
                prep.finish((kept, act), y)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::dense_activate(z, act)),
        }
    }

    fn dense_act_grad(
        kept: FloatTensor<Self>,
        dy: FloatTensor<Self>,
        act: Act,
    ) -> FloatTensor<Self> {
        untracked::<B, C>(B::dense_act_grad(
            kept.into_primitive(),
            dy.into_primitive(),
            act,
        ))
    }

    fn dense_grad_weight(x: FloatTensor<Self>, d: FloatTensor<Self>) -> FloatTensor<Self> {
        untracked::<B, C>(B::dense_grad_weight(x.into_primitive(), d.into_primitive()))
    }

    fn dense_grad_bias(d: FloatTensor<Self>) -> FloatTensor<Self> {
        untracked::<B, C>(B::dense_grad_bias(d.into_primitive()))
    }

    fn dense_grad_input(d: FloatTensor<Self>, w: FloatTensor<Self>) -> FloatTensor<Self> {
        untracked::<B, C>(B::dense_grad_input(d.into_primitive(), w.into_primitive()))
    }
}

fn untracked<B: Backend, C: CheckpointStrategy>(t: FloatTensor<B>) -> FloatTensor<Autodiff<B, C>> {
    <Autodiff<B, C> as AutodiffBackend>::from_inner(t)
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

/// `σ(x W + b)` through `layer` (`act = None`: the affine map alone).
pub fn dense(x: Tensor<2>, layer: &Linear, act: Option<Activation>) -> Tensor<2> {
    if !fused(&x) {
        let y = layer.forward(x);
        return match act {
            Some(a) => a.apply(y),
            None => y,
        };
    }
    let w = layer.weight.val();
    let b = match &layer.bias {
        Some(b) => b.val(),
        None => Tensor::zeros([w.dims()[1]], &x.device()),
    };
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

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::Module;
    use burn::nn::LinearConfig;
    use burn::tensor::Distribution;

    fn close(a: Vec<f32>, b: Vec<f32>, what: &str) {
        assert_eq!(a.len(), b.len(), "{what}");
        for (i, (x, y)) in a.iter().zip(&b).enumerate() {
            assert!(
                (x - y).abs() <= 1e-4 * (1.0 + y.abs()),
                "{what}[{i}]: fused {x} vs burn {y}"
            );
        }
    }

    /// Values and every gradient equal burn's `Linear` + activation, for each σ and for each
    /// subset of tracked inputs (frozen weights, constant input).
    #[test]
    fn matches_burns_linear_and_activation_forward_and_backward() {
        let dev = Device::flex().autodiff();
        let acts = [
            None,
            Some(Activation::Relu),
            Some(Activation::Tanh),
            Some(Activation::LeakyRelu),
            Some(Activation::Swish),
            Some(Activation::Selu),
        ];
        for act in acts {
            for (track_x, track_w) in [(true, true), (false, true), (true, false)] {
                let layer = LinearConfig::new(7, 5).init(&dev);
                let layer = if track_w { layer } else { layer.no_grad() };
                // A column slice, so the input is a strided view.
                let wide = Tensor::<2>::random([9, 10], Distribution::Normal(0.0, 2.0), &dev);
                let x0 = wide.slice([0..9, 2..9]);
                let x = if track_x { x0.require_grad() } else { x0 };
                // Concatenated behind other columns, as in a DenseNet, so the gradient that
                // reaches the layer is a strided slice too.
                let other = Tensor::<2>::ones([9, 3], &dev);
                let probe = Tensor::<2>::random([9, 8], Distribution::Normal(0.0, 1.0), &dev);
                let loss =
                    |y: Tensor<2>| (Tensor::cat(vec![other.clone(), y], 1) * probe.clone()).sum();
                let fused = dense(x.clone(), &layer, act);
                let stock = layer.forward(x.clone());
                let stock = act.map_or(stock.clone(), |a| a.apply(stock));
                let what = format!("{act:?} x:{track_x} w:{track_w}");
                close(
                    crate::to_vec(fused.clone()),
                    crate::to_vec(stock.clone()),
                    &what,
                );
                let g_fused = loss(fused).backward();
                let g_stock = loss(stock).backward();
                let grad = |t: &Tensor<2>, g| t.grad(g).map(crate::to_vec);
                let grad1 = |t: &Tensor<1>, g| t.grad(g).map(crate::to_vec);
                let w = layer.weight.val();
                let b = layer.bias.as_ref().map(|b| b.val()).expect("bias");
                for (name, f, s) in [
                    ("dx", grad(&x, &g_fused), grad(&x, &g_stock)),
                    ("dW", grad(&w, &g_fused), grad(&w, &g_stock)),
                    ("db", grad1(&b, &g_fused), grad1(&b, &g_stock)),
                ] {
                    assert_eq!(f.is_some(), s.is_some(), "{what} {name} presence");
                    if let (Some(f), Some(s)) = (f, s) {
                        close(f, s, &format!("{what} {name}"));
                    }
                }
            }
        }
    }

    #[test]
    fn activation_alone_matches_burns_forward_and_backward() {
        let dev = Device::flex().autodiff();
        for act in [
            Activation::Relu,
            Activation::Tanh,
            Activation::LeakyRelu,
            Activation::Swish,
            Activation::Selu,
        ] {
            let x =
                Tensor::<2>::random([6, 4], Distribution::Normal(0.0, 2.0), &dev).require_grad();
            let probe = Tensor::<2>::random([6, 4], Distribution::Normal(0.0, 1.0), &dev);
            let (fused, stock) = (activate(x.clone(), act), act.apply(x.clone()));
            close(
                crate::to_vec(fused.clone()),
                crate::to_vec(stock.clone()),
                &format!("{act:?}"),
            );
            let g_fused = (fused * probe.clone()).sum().backward();
            let g_stock = (stock * probe).sum().backward();
            let grad = |g| x.grad(g).map(crate::to_vec).expect("x is tracked");
            close(grad(&g_fused), grad(&g_stock), &format!("{act:?} dx"));
        }
    }

    #[test]
    fn large_layers_split_over_threads_give_the_serial_result() {
        let dev = Device::flex();
        let layer = LinearConfig::new(300, 200).init(&dev);
        let x = Tensor::<2>::random([256, 300], Distribution::Normal(0.0, 1.0), &dev);
        let serial = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let pair = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        let run = |pool: &rayon::ThreadPool| {
            pool.install(|| crate::to_vec(dense(x.clone(), &layer, Some(Activation::Relu))))
        };
        close(run(&pair), run(&serial), "2 threads vs 1");
    }

    #[test]
    fn fast_exp_is_accurate_over_the_range_swish_sees() {
        let mut worst = 0.0f64;
        for i in -8000..=8000 {
            let x = i as f32 * 0.01;
            let (fast, exact) = (f64::from(exp(x)), f64::from(x).exp());
            worst = worst.max((fast - exact).abs() / exact);
        }
        assert!(
            worst < 4.0 * f64::from(f32::EPSILON),
            "relative error {worst:e}"
        );
        assert!(exp(f32::NAN).is_nan());
        assert!(exp(-1e4) < 1e-37 && exp(1e4) > 1e38);
    }

    #[test]
    fn nan_inputs_propagate() {
        let dev = Device::flex();
        let layer = LinearConfig::new(2, 3).init(&dev);
        let x = Tensor::<2>::from_data([[f32::NAN, 1.0]], &dev);
        for act in [Activation::Relu, Activation::LeakyRelu, Activation::Swish] {
            let y = crate::to_vec(dense(x.clone(), &layer, Some(act)));
            assert!(y.iter().all(|v| v.is_nan()), "{act:?}: {y:?}");
        }
    }
}
