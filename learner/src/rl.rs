//! What one RL update works on: the actor, the twin critics and their targets, SAC's
//! temperature, their optimisers and the noise generator, with the pieces SAC and TD3 share
//! (the critic regression step, target tracking). This is the part of an [`crate::Agent`] that
//! [`crate::sac`] and [`crate::td3`] change; OFENet is not in it (an update reads its features
//! through a [`crate::features::FeatureView`]).

use crate::adam::Adam;
use crate::config::LearnerConfig;
use apex_nets::burn::module::{Module, Param};
use apex_nets::burn::tensor::{Device, Tensor};
use apex_nets::{Actor, TwinCritic, from_rows, polyak, to_vec};
use rand::rngs::StdRng;
use rand_distr::{Distribution, StandardNormal};
use serde::Serialize;

/// SAC's temperature, `α = exp(log_alpha)`, as a module so Adam and checkpoints treat it like
/// any other parameter.
#[derive(Module, Debug)]
pub struct Temperature {
    pub log_alpha: Param<Tensor<1>>,
}

/// What one update reports.
#[derive(Clone, Debug, Default, Serialize)]
pub struct UpdateStats {
    pub critic_loss: f32,
    pub actor_loss: Option<f32>,
    pub aux_loss: Option<f32>,
    pub alpha: Option<f32>,
    pub q_mean: f32,
    /// `|Q1(s, a) − y|` per row: the new priorities of a prioritized batch.
    #[serde(skip)]
    pub td_abs: Vec<f32>,
}

/// A minibatch on the device; `not_done = 1 − terminated`.
pub struct BatchTensors {
    pub n: usize,
    pub s: Tensor<2>,
    pub a: Tensor<2>,
    pub r: Tensor<2>,
    pub s_next: Tensor<2>,
    pub not_done: Tensor<2>,
    /// Importance-sampling weights of a prioritized batch (`n × 1`); `None` = uniform.
    pub w: Option<Tensor<2>>,
}

pub struct Rl {
    pub(crate) act_dim: usize,
    /// Plain device for data; parameters live on its autodiff twin.
    pub(crate) data: Device,
    pub(crate) actor: Actor,
    pub(crate) actor_target: Option<Actor>,
    pub(crate) critic: TwinCritic,
    pub(crate) critic_target: TwinCritic,
    pub(crate) temperature: Option<Temperature>,
    pub(crate) opt_actor: Adam,
    pub(crate) opt_critic: Adam,
    pub(crate) opt_alpha: Adam,
    pub(crate) rng: StdRng,
}

impl Rl {
    /// Standard normal noise, `n × act_dim`, from the agent's own generator.
    pub(crate) fn randn(&mut self, n: usize) -> Tensor<2> {
        let v: Vec<f32> = (0..n * self.act_dim)
            .map(|_| StandardNormal.sample(&mut self.rng))
            .collect();
        from_rows(&v, n, self.act_dim, &self.data)
    }

    /// Target critics (and TD3's target actor) follow the online ones.
    pub(crate) fn track_targets(&mut self, tau: f64) {
        // Moved through, not cloned, so `polyak` updates the targets' buffers in place.
        replace_with::replace_with_or_abort(&mut self.critic_target, |t| {
            polyak(t, &self.critic, tau)
        });
        if let Some(t) = self.actor_target.take() {
            self.actor_target = Some(polyak(t, &self.actor, tau));
        }
    }
}

/// `min_θ Σ_i w (Q_i(z_sa) − y)²` for both critics (eq. 3.2, without the ½; `w` = 1 unless
/// the batch is prioritized); returns the loss, the mean of `Q1` and `|Q1 − y|` per row.
pub(crate) fn critic_step(
    critic: &mut TwinCritic,
    opt: &mut Adam,
    cfg: &LearnerConfig,
    z_sa: Tensor<2>,
    y: Tensor<2>,
    w: Option<&Tensor<2>>,
) -> (f32, f32, Vec<f32>) {
    let (q1, q2) = critic.forward(z_sa);
    let q1_plain = q1.clone().without_autodiff();
    let q_mean = q1_plain.clone().mean().into_scalar::<f32>();
    let td_abs = to_vec((q1_plain - y.clone().without_autodiff()).abs());
    let (e1, e2) = ((q1 - y.clone()).square(), (q2 - y).square());
    let loss = match w {
        Some(w) => (e1 * w.clone()).mean() + (e2 * w.clone()).mean(),
        None => e1.mean() + e2.mean(),
    };
    let value = loss.clone().into_scalar::<f32>();
    let grads = loss.backward();
    opt.step(cfg.lr.critic, critic, grads);
    (value, q_mean, td_abs)
}
