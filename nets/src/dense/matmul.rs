//! The GEMM under every dense op: operands read by their strides (transposes, column
//! slices) and large products split by output columns over the calling rayon pool.

use burn::backend::flex::FlexTensor;
use burn::tensor::TensorData;
use rayon::prelude::*;
use std::sync::atomic::{AtomicU64, Ordering};

/// Multiply-adds of every GEMM this process has run: what a benchmark divides by its time to
/// give GFLOP/s against the cores' FMA peak (one relaxed add per product, not per element).
static MULTIPLY_ADDS: AtomicU64 = AtomicU64::new(0);

/// The multiply-adds of all dense GEMMs so far (two flops each).
pub fn multiply_adds() -> u64 {
    MULTIPLY_ADDS.load(Ordering::Relaxed)
}

/// A tensor whose storage is exactly its elements, row-major.
pub(super) fn packed(t: FlexTensor) -> FlexTensor {
    let exact = t.layout().start_offset() == 0
        && t.as_slice::<f32>()
            .is_some_and(|s| s.len() * 4 == t.bytes().len());
    if exact { t } else { t.to_contiguous() }
}

/// A 2-d tensor a GEMM can read as it lies: any non-negative strides and offset (a column
/// slice of a DenseNet gradient, a transposed view); anything else is copied once.
pub(super) fn strided(t: FlexTensor) -> FlexTensor {
    let layout = t.layout();
    let readable = layout.num_dims() == 2 && layout.strides().iter().all(|&s| s >= 0);
    if readable { t } else { t.to_contiguous() }
}

pub(super) fn values(t: &FlexTensor) -> &[f32] {
    t.as_slice::<f32>().expect("dense layers compute in f32")
}

pub(super) fn dims2(t: &FlexTensor) -> [usize; 2] {
    match t.layout().shape().dims::<2>() {
        [r, c] => [r, c],
    }
}

pub(super) fn from_vec(v: Vec<f32>, shape: [usize; 2]) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(v, shape))
}

/// A `rows × cols` matrix operand: element `(r, c)` is `data[r * rs + c * cs]`.
pub(super) struct Mat<'a> {
    pub(super) data: &'a [f32],
    pub(super) rows: usize,
    pub(super) cols: usize,
    pub(super) rs: isize,
    pub(super) cs: isize,
}

impl<'a> Mat<'a> {
    /// A [`strided`] 2-d tensor, or its transpose (by strides, without moving it).
    pub(super) fn of(t: &'a FlexTensor, transposed: bool) -> Self {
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
    pub(super) fn span(&self) -> usize {
        self.rows.saturating_sub(1) * self.rs as usize
            + self.cols.saturating_sub(1) * self.cs as usize
    }
}

/// GEMMs with at least this many multiply-adds are split over the current rayon pool: below
/// it, waking the other threads costs more than they save (measured on 2 cores: 256×256×256
/// gains 30 %, 256×1024×12 loses 40 %).
pub const PARALLEL_MACS: usize = 1 << 23;
/// Narrowest column block a thread gets.
pub(super) const MIN_BLOCK_COLS: usize = 64;

/// `dst` shared by the threads of [`gemm`], each writing its own columns.
#[derive(Clone, Copy)]
pub(super) struct Columns(*mut f32);
// SAFETY: the blocks of `gemm` write disjoint column ranges of one buffer.
unsafe impl Send for Columns {}
unsafe impl Sync for Columns {}

impl Columns {
    pub(super) fn at(self, col: usize) -> *mut f32 {
        self.0.wrapping_add(col)
    }
}

/// `dst (row-major) = [dst +] lhs · rhs`.
///
/// Large products are split by columns of `dst`, one serial `gemm` call per thread, rather than
/// left to `gemm`'s own threading: that packs a row-major operand on one thread before the
/// parallel part (`dx = d Wᵀ` ran 1.5× slower than `y = x W` on 2 threads), while a column block
/// packs only its own slice of the operand.
pub(super) fn gemm(dst: &mut [f32], accumulate: bool, lhs: Mat, rhs: Mat) {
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
    MULTIPLY_ADDS.fetch_add((m * n * k) as u64, Ordering::Relaxed);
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

/// `op(a) · op(b)` as a new tensor, `op` the transpose where asked.
pub(super) fn product(
    a: FlexTensor,
    a_transposed: bool,
    b: FlexTensor,
    b_transposed: bool,
) -> FlexTensor {
    let (a, b) = (strided(a), strided(b));
    let (a, b) = (Mat::of(&a, a_transposed), Mat::of(&b, b_transposed));
    let shape = [a.rows, b.cols];
    let mut out = vec![0.0; a.rows * b.cols];
    gemm(&mut out, false, a, b);
    from_vec(out, shape)
}
