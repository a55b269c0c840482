use crate::{Activation, activate, dense, dense_bn};
use burn::module::{Module, Param};
use burn::nn::{BatchNorm, BatchNormConfig, Linear, LinearConfig};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

/// How hidden layers connect (thesis §3.4, "connectivity architecture").
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Arch {
    /// `h_i = σ(W_i h_{i-1})`.
    Mlp,
    /// `h_i = σ(W_i h_{i-1}) + h_{i-1}` after a first projection to `units`.
    Resnet,
    /// D2RL (Sinha et al.): the network input is concatenated to every hidden layer's input.
    D2rl,
    /// MLP-DenseNet: `y_i = [y_{i-1}, σ(BN(W_i y_{i-1}))]`; `units` is the growth per layer.
    #[default]
    Densenet,
}

/// Hidden layers of an actor, critic or OFENet branch.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TorsoConfig {
    pub arch: Arch,
    /// Width of each hidden layer (for DenseNet: units added per layer).
    pub units: usize,
    pub layers: usize,
    pub activation: Activation,
    /// BatchNorm after each linear layer, before the activation.
    pub batch_norm: bool,
}

impl Default for TorsoConfig {
    /// The thesis' actor and critic (chapter 3): MLP-DenseNet, 2 layers of 2048, ReLU, no BN.
    fn default() -> Self {
        Self {
            arch: Arch::Densenet,
            units: 2048,
            layers: 2,
            activation: Activation::Relu,
            batch_norm: false,
        }
    }
}

impl TorsoConfig {
    /// Width of the features this torso produces from `in_dim` inputs.
    pub fn out_dim(&self, in_dim: usize) -> usize {
        match (self.arch, self.layers) {
            (_, 0) => in_dim,
            (Arch::Densenet, l) => in_dim + l * self.units,
            _ => self.units,
        }
    }

    pub fn init(&self, in_dim: usize, device: &Device) -> Torso {
        let u = self.units;
        let layers = (0..self.layers)
            .map(|i| {
                let d_in = match (self.arch, i) {
                    (Arch::Densenet, i) => in_dim + i * u,
                    (_, 0) => in_dim,
                    (Arch::D2rl, _) => u + in_dim,
                    _ => u,
                };
                LinearConfig::new(d_in, u).init(device)
            })
            .collect();
        let norms = match self.batch_norm {
            true => (0..self.layers)
                .map(|_| BatchNormConfig::new(u).init(device))
                .collect(),
            false => Vec::new(),
        };
        Torso {
            layers,
            norms,
            arch: self.arch,
            activation: self.activation,
            in_dim,
            out_dim: self.out_dim(in_dim),
        }
    }
}

/// The hidden part of a network; its output is the "penultimate features" whose effective rank
/// the learner reports.
#[derive(Module, Debug)]
pub struct Torso {
    layers: Vec<Linear>,
    norms: Vec<BatchNorm>,
    #[module(skip)]
    arch: Arch,
    #[module(skip)]
    activation: Activation,
    #[module(skip)]
    in_dim: usize,
    #[module(skip)]
    out_dim: usize,
}

impl Torso {
    pub fn in_dim(&self) -> usize {
        self.in_dim
    }

    pub fn out_dim(&self) -> usize {
        self.out_dim
    }

    /// This torso in eval mode with every BatchNorm folded into its layer's weights:
    /// `γ (x W + b − μ) / √(σ² + ε) + β = x (W g) + ((b − μ) g + β)` with `g = γ / √(σ² + ε)`,
    /// one fused dense op per layer instead of a GEMM and BatchNorm's eight tensor ops. For
    /// inference snapshots (actors, and the features an RL update reads): call it on a
    /// [`Module::valid`] torso, and train nothing of the result.
    pub fn folded(&self) -> Torso {
        let layers = match self.norms.is_empty() {
            true => self.layers.clone(),
            false => (self.layers.iter().zip(&self.norms))
                .map(|(layer, bn)| fold(layer, bn))
                .collect(),
        };
        Torso {
            layers,
            norms: Vec::new(),
            arch: self.arch,
            activation: self.activation,
            in_dim: self.in_dim,
            out_dim: self.out_dim,
        }
    }

    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let mut h = x.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            let input = match (self.arch, i) {
                (Arch::D2rl, 1..) => Tensor::cat(vec![h.clone(), x.clone()], 1),
                _ => h.clone(),
            };
            let y = match self.norms.get(i) {
                Some(bn) if trains(bn, &input) => {
                    let (y, mean, var) = dense_bn(input, layer, bn, self.activation);
                    track_statistics(bn, mean, var);
                    y
                }
                Some(bn) => activate(bn.forward(dense(input, layer, None)), self.activation),
                None => dense(input, layer, Some(self.activation)),
            };
            h = match (self.arch, i) {
                (Arch::Densenet, _) => Tensor::cat(vec![h, y], 1),
                (Arch::Resnet, 1..) => y + h,
                _ => y,
            };
        }
        h
    }
}

/// burn's rule for BatchNorm's train mode: a device that records gradients, and a layer that
/// is not frozen.
fn trains(bn: &BatchNorm, x: &Tensor<2>) -> bool {
    x.device().is_autodiff() && bn.training.is_enabled()
}

/// `running ← (1 − momentum) running + momentum · batch`, for the mean and the biased
/// variance, as burn's `BatchNorm::forward` does in train mode.
fn track_statistics(bn: &BatchNorm, mean: Tensor<1>, var: Tensor<1>) {
    let m = bn.momentum;
    for (running, batch) in [(&bn.running_mean, mean), (&bn.running_var, var)] {
        let old = running.value_sync().to_device(&batch.device());
        let new = old.mul_scalar(1.0 - m).add(batch.detach().mul_scalar(m));
        running.update(new.detach());
    }
}

/// `layer` followed by eval-mode `bn`, as one affine map (see [`Torso::folded`]).
fn fold(layer: &Linear, bn: &BatchNorm) -> Linear {
    let g = bn.gamma.val() / bn.running_var.value().add_scalar(bn.epsilon).sqrt();
    let weight = layer.weight.val() * g.clone().unsqueeze_dim(0);
    let bias = match &layer.bias {
        Some(b) => b.val(),
        None => Tensor::zeros(g.dims(), &g.device()),
    };
    let bias = (bias - bn.running_mean.value()) * g + bn.beta.val();
    Linear {
        weight: Param::from_tensor(weight),
        bias: Some(Param::from_tensor(bias)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(arch: Arch, units: usize, layers: usize, batch_norm: bool) -> TorsoConfig {
        TorsoConfig {
            arch,
            units,
            layers,
            activation: Activation::Swish,
            batch_norm,
        }
    }

    #[test]
    fn output_widths_follow_the_connectivity() {
        let dev = Device::flex();
        let x = Tensor::<2>::ones([4, 5], &dev);
        for (arch, want) in [
            (Arch::Densenet, 5 + 3 * 7),
            (Arch::Mlp, 7),
            (Arch::Resnet, 7),
            (Arch::D2rl, 7),
        ] {
            for bn in [false, true] {
                let c = cfg(arch, 7, 3, bn);
                let t = c.init(5, &dev);
                assert_eq!(c.out_dim(5), want, "{arch:?}");
                assert_eq!(t.out_dim(), want);
                assert_eq!(t.forward(x.clone()).dims(), [4, want], "{arch:?} bn={bn}");
            }
        }
    }

    #[test]
    fn a_folded_torso_is_the_eval_mode_torso() {
        let dev = Device::flex().autodiff();
        let normal = |shape: [usize; 2]| {
            Tensor::<2>::random(shape, burn::tensor::Distribution::Normal(0.5, 2.0), &dev)
        };
        for arch in [Arch::Densenet, Arch::Mlp] {
            let mut t = cfg(arch, 6, 3, true).init(5, &dev);
            // A few train-mode passes move the running statistics off their initial 0 and 1;
            // an Adam-free nudge of γ and β does the same for the affine part.
            for _ in 0..4 {
                t.forward(normal([64, 5]));
            }
            t = t.map(&mut Nudge);
            let eval = t.valid();
            let x = normal([16, 5]).without_autodiff();
            let want = crate::to_vec(eval.forward(x.clone()));
            let got = crate::to_vec(eval.folded().forward(x));
            for (w, g) in want.iter().zip(&got) {
                assert!(
                    (w - g).abs() <= 1e-4 * (1.0 + w.abs()),
                    "{arch:?}: {w} vs {g}"
                );
            }
            assert!(eval.folded().norms.is_empty());
        }
    }

    #[test]
    fn train_mode_layers_track_running_statistics_as_burns_batch_norm() {
        let dev = Device::flex().autodiff();
        let c = cfg(Arch::Densenet, 6, 2, true);
        let fused = c.init(5, &dev);
        // Its own running statistics (a clone would share them).
        let stock = c.init(5, &dev).load_record(fused.clone().into_record());
        let close = |a: Vec<f32>, b: Vec<f32>, what: &str| {
            for (x, y) in a.iter().zip(&b) {
                assert!(
                    (x - y).abs() <= 1e-4 * (1.0 + y.abs()),
                    "{what}: {x} vs {y}"
                );
            }
        };
        for _ in 0..3 {
            let x =
                Tensor::<2>::random([32, 5], burn::tensor::Distribution::Normal(1.0, 2.0), &dev);
            let got = crate::to_vec(fused.forward(x.clone()));
            // burn's layers, one by one.
            let mut h = x;
            for (layer, bn) in stock.layers.iter().zip(&stock.norms) {
                let y = stock.activation.apply(bn.forward(layer.forward(h.clone())));
                h = Tensor::cat(vec![h, y], 1);
            }
            close(got, crate::to_vec(h), "output");
        }
        for (f, s) in fused.norms.iter().zip(&stock.norms) {
            close(
                crate::to_vec(f.running_mean.value()),
                crate::to_vec(s.running_mean.value()),
                "running mean",
            );
            close(
                crate::to_vec(f.running_var.value()),
                crate::to_vec(s.running_var.value()),
                "running var",
            );
            assert_ne!(
                crate::to_vec(f.running_var.value()),
                vec![1.0; 6],
                "the statistics moved"
            );
        }
    }

    /// Adds 0.3 to every float parameter, so γ ≠ 1 and β ≠ 0.
    struct Nudge;
    impl burn::module::ModuleMapper for Nudge {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            param.map(|t| t.add_scalar(0.3))
        }
    }

    #[test]
    fn densenet_keeps_its_input_as_the_first_columns() {
        let dev = Device::flex();
        let x = Tensor::<2>::random([3, 4], burn::tensor::Distribution::Normal(0.0, 1.0), &dev);
        let y = cfg(Arch::Densenet, 6, 2, false)
            .init(4, &dev)
            .forward(x.clone());
        let head = crate::to_vec(y.slice([0..3, 0..4]));
        assert_eq!(head, crate::to_vec(x));
    }
}
