use crate::{Activation, activate, dense};
use burn::module::Module;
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

    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let mut h = x.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            let input = match (self.arch, i) {
                (Arch::D2rl, 1..) => Tensor::cat(vec![h.clone(), x.clone()], 1),
                _ => h.clone(),
            };
            let y = match self.norms.get(i) {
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
