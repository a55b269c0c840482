use burn::backend::Flex;
use burn::tensor::{Device, Tensor, TensorData};

/// A `rows × cols` tensor from row-major `f32` data.
pub fn from_rows(data: &[f32], rows: usize, cols: usize, device: &Device) -> Tensor<2> {
    debug_assert_eq!(data.len(), rows * cols);
    Tensor::from_data(TensorData::new(data.to_vec(), [rows, cols]), device)
}

/// The tensor's elements, row-major.
pub fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .try_into_vec::<f32>()
        .expect("networks compute in f32")
}

/// Runs `f` on the tensor's elements, row-major: read in place when they already are host
/// memory (a contiguous tensor of the CPU backend), copied out otherwise.
pub fn with_values<const D: usize, R>(t: Tensor<D>, f: impl FnOnce(&[f32]) -> R) -> R {
    if let Ok(flex) = t.clone().try_into_primitive::<Flex>()
        && let Some(values) = flex.as_slice::<f32>()
    {
        return f(values);
    }
    let data = t.into_data();
    f(data.as_slice::<f32>().expect("networks compute in f32"))
}
