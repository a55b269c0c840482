use burn::backend::Flex;
use burn::module::Param;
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

/// Elements per task when an elementwise pass over a parameter (an optimiser step, target
/// tracking) is split over the current rayon pool; passes under two chunks stay on one thread.
pub const PARALLEL_CHUNK: usize = 1 << 15;

/// `param` with `f` applied to its values: in the parameter's own buffer when nothing else
/// holds it (a copy otherwise), back on its device and as tracked as it was.
pub fn update_values<const D: usize>(
    param: Param<Tensor<D>>,
    f: impl FnOnce(&mut [f32]),
) -> Param<Tensor<D>> {
    let (id, value, mapper) = param.consume();
    let (device, tracked) = (value.device(), value.is_require_grad());
    let mut data = value.without_autodiff().into_data();
    f(data.as_mut_slice::<f32>().expect("networks compute in f32"));
    let tensor = Tensor::from_data(data, &device);
    let tensor = if tracked {
        tensor.require_grad()
    } else {
        tensor
    };
    Param::from_mapped_value(id, tensor, mapper)
}
