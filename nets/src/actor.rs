use crate::{Torso, TorsoConfig, dense};
use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Tensor, activation};
use serde::{Deserialize, Serialize};

/// Bounds of the Gaussian policy's log standard deviation (as in the SAC reference code).
pub const LOG_STD_MIN: f64 = -20.0;
pub const LOG_STD_MAX: f64 = 2.0;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActorKind {
    /// SAC: tanh-squashed Gaussian, outputs mean and log std.
    Gaussian,
    /// TD3: `tanh` of the output.
    Deterministic,
}

impl From<apex_proto::Algo> for ActorKind {
    fn from(algo: apex_proto::Algo) -> Self {
        match algo {
            apex_proto::Algo::Sac => Self::Gaussian,
            apex_proto::Algo::Td3 => Self::Deterministic,
        }
    }
}

/// The policy network. Actions live in `[-1, 1]^act_dim`; the env boundary rescales them.
#[derive(Module, Debug)]
pub struct Actor {
    torso: Torso,
    out: Linear,
    #[module(skip)]
    kind: ActorKind,
    #[module(skip)]
    act_dim: usize,
}

impl Actor {
    pub fn new(
        kind: ActorKind,
        in_dim: usize,
        act_dim: usize,
        cfg: &TorsoConfig,
        device: &Device,
    ) -> Self {
        let torso = cfg.init(in_dim, device);
        let outputs = match kind {
            ActorKind::Gaussian => 2 * act_dim,
            ActorKind::Deterministic => act_dim,
        };
        Self {
            out: LinearConfig::new(torso.out_dim(), outputs).init(device),
            torso,
            kind,
            act_dim,
        }
    }

    pub fn kind(&self) -> ActorKind {
        self.kind
    }

    pub fn in_dim(&self) -> usize {
        self.torso.in_dim()
    }

    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// Gaussian: `(mean, log_std)` with log std clamped; deterministic: `(pre-tanh output, _)`.
    fn heads(&self, x: Tensor<2>) -> (Tensor<2>, Option<Tensor<2>>) {
        let y = dense(self.torso.forward(x), &self.out, None);
        match self.kind {
            ActorKind::Deterministic => (y, None),
            ActorKind::Gaussian => {
                let mut parts = y.chunk(2, 1);
                let log_std = parts.pop().map(|l| l.clamp(LOG_STD_MIN, LOG_STD_MAX));
                (parts.remove(0), log_std)
            }
        }
    }

    /// The greedy action `tanh(μ(x))`, used for evaluation and by TD3.
    pub fn mean_action(&self, x: Tensor<2>) -> Tensor<2> {
        activation::tanh(self.heads(x).0)
    }

    /// SAC's reparameterised sample `a = tanh(μ + σ ε)` and its log-probability with the tanh
    /// correction `log π(a|s) = Σ log N(u; μ, σ) − Σ log(1 − tanh²(u))` (Haarnoja et al. 2018,
    /// eq. 21; `1e-6` keeps the log finite at the bounds). A deterministic actor returns
    /// `tanh(μ)` and zeros.
    pub fn sample(&self, x: Tensor<2>, eps: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let (mean, log_std) = self.heads(x);
        let Some(log_std) = log_std else {
            let zeros = mean.zeros_like().sum_dim(1);
            return (activation::tanh(mean), zeros);
        };
        let a = activation::tanh(mean + log_std.clone().exp() * eps.clone());
        let half_log_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
        let log_prob = eps.square().mul_scalar(-0.5)
            - log_std
            - half_log_2pi
            - (a.clone().square().neg().add_scalar(1.0 + 1e-6)).log();
        (a, log_prob.sum_dim(1))
    }
}
