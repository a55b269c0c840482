use crate::{Torso, TorsoConfig, dense};
use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Tensor};

/// One Q-network: a torso and a linear output.
#[derive(Module, Debug)]
pub struct QNet {
    torso: Torso,
    out: Linear,
}

impl QNet {
    fn new(in_dim: usize, cfg: &TorsoConfig, device: &Device) -> Self {
        let torso = cfg.init(in_dim, device);
        Self {
            out: LinearConfig::new(torso.out_dim(), 1).init(device),
            torso,
        }
    }
}

/// Clipped double Q (Fujimoto et al. 2018): two independent critics on the same input.
#[derive(Module, Debug)]
pub struct TwinCritic {
    q1: QNet,
    q2: QNet,
}

impl TwinCritic {
    pub fn new(in_dim: usize, cfg: &TorsoConfig, device: &Device) -> Self {
        Self {
            q1: QNet::new(in_dim, cfg, device),
            q2: QNet::new(in_dim, cfg, device),
        }
    }

    /// `(Q1(x), Q2(x))`, each `batch × 1`.
    pub fn forward(&self, x: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        (
            dense(self.q1.torso.forward(x.clone()), &self.q1.out, None),
            dense(self.q2.torso.forward(x), &self.q2.out, None),
        )
    }

    /// `min(Q1, Q2)`.
    pub fn min_q(&self, x: Tensor<2>) -> Tensor<2> {
        let (q1, q2) = self.forward(x);
        q1.min_pair(q2)
    }

    /// `Q1`'s penultimate features, the matrix `srank` is computed on.
    pub fn features(&self, x: Tensor<2>) -> Tensor<2> {
        self.q1.torso.forward(x)
    }
}
