use crate::{PARALLEL_CHUNK, update_values, with_values};
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::tensor::Tensor;
use rayon::prelude::*;

struct Collect(Vec<Tensor<1>>);

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0
            .push(param.val().without_autodiff().flatten(0, D - 1));
    }
}

struct Track {
    online: std::vec::IntoIter<Tensor<1>>,
    tau: f32,
}

impl ModuleMapper for Track {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let Some(online) = self.online.next() else {
            return param;
        };
        let tau = self.tau;
        // One pass over the target's own buffer (unshared: `polyak` owns the target module).
        update_values(param, |theta_t| {
            with_values(online, |theta| {
                let track = |(t, o): (&mut [f32], &[f32])| {
                    t.iter_mut()
                        .zip(o)
                        .for_each(|(t, &o)| *t = (1.0 - tau) * *t + tau * o);
                };
                match theta.len() >= 2 * PARALLEL_CHUNK {
                    true => theta_t
                        .par_chunks_mut(PARALLEL_CHUNK)
                        .zip(theta.par_chunks(PARALLEL_CHUNK))
                        .for_each(track),
                    false => track((theta_t, theta)),
                }
            })
        })
    }
}

/// `θ' ← τ θ + (1 − τ) θ'` for every float parameter, matched by traversal order (the two
/// modules must share one definition). BatchNorm running statistics are visited as floats by
/// burn, so a target OFENet tracks them the same way. Large parameters are split over the
/// current rayon pool.
pub fn polyak<M: Module>(target: M, online: &M, tau: f64) -> M {
    let mut collect = Collect(Vec::new());
    online.visit(&mut collect);
    target.map(&mut Track {
        online: collect.0.into_iter(),
        tau: tau as f32,
    })
}

struct Renumber(u64);

impl ModuleMapper for Renumber {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (_, tensor, mapper) = param.consume();
        self.0 += 1;
        Param::from_mapped_value(ParamId::from(self.0), tensor, mapper)
    }
}

/// Gives the parameters ids `base + 1, base + 2, …` in traversal order. Optimiser state is keyed
/// by parameter id, so a network rebuilt in another process from the same config gets the ids
/// its saved optimiser state refers to.
pub fn stable_ids<M: Module>(module: M, base: u64) -> M {
    module.map(&mut Renumber(base))
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::LinearConfig;
    use burn::tensor::Device;

    #[test]
    fn moves_the_target_tau_of_the_way() {
        let dev = Device::flex();
        let a = LinearConfig::new(3, 2).init(&dev);
        let b = LinearConfig::new(3, 2).init(&dev);
        let wa = crate::to_vec(a.weight.val());
        let wb = crate::to_vec(b.weight.val());
        let t = polyak(a, &b, 0.25);
        for ((x, y), z) in wa.iter().zip(&wb).zip(crate::to_vec(t.weight.val())) {
            assert!((0.75 * x + 0.25 * y - z).abs() < 1e-6);
        }
    }
}
