use crate::{Activation, Arch, Torso, TorsoConfig, dense};
use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Int, Tensor};
use serde::{Deserialize, Serialize};

/// OFENet's shape (thesis §2.3; defaults from §2.4 and §3.3.2).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OfenetConfig {
    /// Layers per branch (`phi_s` and `phi_sa` alike); the paper uses 8 (6 for Hopper,
    /// Walker2d, Ant).
    pub layers: usize,
    /// Units each branch adds in total, split evenly over its layers (paper: 240).
    pub total_units: usize,
    pub activation: Activation,
    /// BatchNorm in every layer (train mode for the aux step, eval mode for features).
    pub batch_norm: bool,
    /// Observation dimensions the head predicts; empty = all. Contact forces are excluded here
    /// for Ant and Humanoid, as the paper does.
    pub target_dims: Vec<usize>,
    /// Polyak rate of a target OFENet used for bootstrap features; `None` = no target network
    /// (chapter 2), chapter 3 uses 0.005.
    pub target_tau: Option<f64>,
}

impl Default for OfenetConfig {
    fn default() -> Self {
        Self {
            layers: 8,
            total_units: 240,
            activation: Activation::Swish,
            batch_norm: true,
            target_dims: Vec::new(),
            target_tau: None,
        }
    }
}

impl OfenetConfig {
    pub(crate) fn branch(&self) -> TorsoConfig {
        TorsoConfig {
            arch: Arch::Densenet,
            units: self.total_units / self.layers.max(1),
            layers: self.layers,
            activation: self.activation,
            batch_norm: self.batch_norm,
        }
    }

    /// Width of `z_s`.
    pub fn z_s_dim(&self, obs_dim: usize) -> usize {
        self.branch().out_dim(obs_dim)
    }

    /// Width of `z_sa`.
    pub fn z_sa_dim(&self, obs_dim: usize, act_dim: usize) -> usize {
        self.branch().out_dim(self.z_s_dim(obs_dim) + act_dim)
    }

    pub fn init(&self, obs_dim: usize, act_dim: usize, device: &Device) -> Ofenet {
        let branch = self.branch();
        let phi_s = branch.init(obs_dim, device);
        let phi_sa = branch.init(phi_s.out_dim() + act_dim, device);
        let predicted = match self.target_dims.len() {
            0 => obs_dim,
            n => n,
        };
        Ofenet {
            head: LinearConfig::new(phi_sa.out_dim(), predicted).init(device),
            phi_s,
            phi_sa,
            target_dims: self.target_dims.clone(),
        }
    }
}

/// Online Feature Extractor Network: `z_s = phi_s(s)`, `z_sa = phi_sa([z_s, a])`, trained only on
/// the auxiliary task of predicting the next observation; RL losses never update it.
#[derive(Module, Debug)]
pub struct Ofenet {
    pub phi_s: Torso,
    pub phi_sa: Torso,
    head: Linear,
    #[module(skip)]
    target_dims: Vec<usize>,
}

impl Ofenet {
    pub fn z_s(&self, s: Tensor<2>) -> Tensor<2> {
        self.phi_s.forward(s)
    }

    pub fn z_sa(&self, z_s: Tensor<2>, a: Tensor<2>) -> Tensor<2> {
        self.phi_sa.forward(Tensor::cat(vec![z_s, a], 1))
    }

    pub fn z_s_dim(&self) -> usize {
        self.phi_s.out_dim()
    }

    /// Both branches with their BatchNorm folded in ([`Torso::folded`]): the eval-mode
    /// features of a [`Module::valid`] OFENet at the cost of its dense layers alone.
    pub fn folded(&self) -> Ofenet {
        Ofenet {
            phi_s: self.phi_s.folded(),
            phi_sa: self.phi_sa.folded(),
            head: self.head.clone(),
            target_dims: self.target_dims.clone(),
        }
    }

    pub fn z_sa_dim(&self) -> usize {
        self.phi_sa.out_dim()
    }

    /// The head's prediction of (the chosen dimensions of) `s'`.
    pub fn predict(&self, s: Tensor<2>, a: Tensor<2>) -> Tensor<2> {
        dense(self.z_sa(self.z_s(s), a), &self.head, None)
    }

    /// `s'` restricted to the predicted dimensions.
    pub fn aux_target(&self, s_next: Tensor<2>) -> Tensor<2> {
        if self.target_dims.is_empty() {
            return s_next;
        }
        let idx: Vec<i64> = self.target_dims.iter().map(|&d| d as i64).collect();
        let idx = Tensor::<1, Int>::from_data(idx.as_slice(), &s_next.device());
        s_next.select(1, idx)
    }

    /// `L_aux = E ‖W_pred z_sa − s'‖²` (thesis eq. 2.1), averaged over batch and dimensions.
    pub fn aux_loss(&self, s: Tensor<2>, a: Tensor<2>, s_next: Tensor<2>) -> Tensor<1> {
        let err = self.predict(s, a) - self.aux_target(s_next);
        err.square().mean()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    #[test]
    fn widths_are_input_plus_layers_times_growth() {
        let dev = Device::flex();
        let cfg = OfenetConfig::default();
        let ofe = cfg.init(17, 6, &dev);
        assert_eq!(ofe.z_s_dim(), 17 + 8 * 30);
        assert_eq!(ofe.z_sa_dim(), 17 + 240 + 6 + 240);
        assert_eq!(cfg.z_sa_dim(17, 6), ofe.z_sa_dim());
        let s = Tensor::<2>::random([5, 17], Distribution::Normal(0.0, 1.0), &dev);
        let a = Tensor::<2>::random([5, 6], Distribution::Normal(0.0, 1.0), &dev);
        let zs = ofe.valid().z_s(s.clone());
        assert_eq!(zs.dims(), [5, 257]);
        assert_eq!(ofe.valid().z_sa(zs, a.clone()).dims(), [5, 503]);
        assert_eq!(ofe.predict(s, a).dims(), [5, 17]);
    }

    #[test]
    fn target_dims_select_what_the_head_predicts() {
        let dev = Device::flex();
        let cfg = OfenetConfig {
            layers: 2,
            total_units: 8,
            target_dims: vec![0, 2],
            ..OfenetConfig::default()
        };
        let ofe = cfg.init(3, 1, &dev);
        let s_next = Tensor::<2>::from_data([[1.0f32, 2.0, 3.0]], &dev);
        assert_eq!(crate::to_vec(ofe.aux_target(s_next)), vec![1.0, 3.0]);
        let s = Tensor::<2>::zeros([4, 3], &dev);
        assert_eq!(ofe.predict(s, Tensor::zeros([4, 1], &dev)).dims(), [4, 2]);
    }
}
