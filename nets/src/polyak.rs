use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::tensor::Tensor;

struct Collect(Vec<Tensor<1>>);

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0
            .push(param.val().without_autodiff().flatten(0, D - 1));
    }
}

struct Track {
    online: std::vec::IntoIter<Tensor<1>>,
    tau: f64,
}

impl ModuleMapper for Track {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let tau = self.tau;
        match self.online.next() {
            Some(online) => param.map(|t| {
                let online = online.reshape(t.dims());
                t.mul_scalar(1.0 - tau) + online.mul_scalar(tau)
            }),
            None => param,
        }
    }
}

/// `θ' ← τ θ + (1 − τ) θ'` for every float parameter, matched by traversal order (the two
/// modules must share one definition). BatchNorm running statistics are visited as floats by
/// burn, so a target OFENet tracks them the same way.
pub fn polyak<M: Module>(target: M, online: &M, tau: f64) -> M {
    let mut collect = Collect(Vec::new());
    online.visit(&mut collect);
    target.map(&mut Track {
        online: collect.0.into_iter(),
        tau,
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
