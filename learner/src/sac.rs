//! One SAC update (Haarnoja et al. 2018) on OFENet features, in the order of the reference
//! implementation: critics, actor, temperature, targets.

use crate::config::LearnerConfig;
use crate::features::FeatureView;
use crate::rl::{BatchTensors, Rl, UpdateStats};
use apex_nets::burn::module::Module;

pub fn update(
    agent: &mut Rl,
    cfg: &LearnerConfig,
    t: &BatchTensors,
    f: &FeatureView,
) -> UpdateStats {
    let gamma = cfg.gamma;
    let temperature = agent
        .temperature
        .as_ref()
        .expect("a SAC agent has a temperature");
    let log_alpha = temperature.log_alpha.val().without_autodiff();
    let alpha = log_alpha.exp().into_scalar::<f32>();

    // Critics: y = r + γ (1 − d) (min_i Q̄_i(z_sa', a') − α log π(a'|s')), a' ~ π(·|s') (eq. 3.3).
    let z_s = f.z_s(t.s.clone());
    let z_sa = f.z_sa(z_s.clone(), t.a.clone());
    let z_s_next = f.target_z_s(t.s_next.clone());
    let eps = agent.randn(t.n);
    let (a_next, logp_next) = agent.actor.valid().sample(z_s_next.clone(), eps);
    let v_next =
        agent.critic_target.min_q(f.target_z_sa(z_s_next, a_next)) - logp_next.mul_scalar(alpha);
    let y = t.r.clone() + t.not_done.clone() * v_next.mul_scalar(gamma);
    let (critic_loss, q_mean, td_abs) = agent.critic_step(cfg, z_sa, y, t.w.as_ref());

    // Actor: min E[α log π(a|s) − min_i Q_i(z_sa(s, a))], a = tanh(μ + σ ε); critics and OFENet
    // are frozen snapshots, so only the actor's weights get gradients.
    let critic = agent.critic.valid();
    let eps = agent.randn(t.n);
    let (a, logp) = agent.actor.sample(z_s.clone(), eps);
    let q = critic.min_q(f.z_sa(z_s, a));
    let actor_loss = (logp.clone().mul_scalar(alpha) - q).mean();
    let actor_loss_value = actor_loss.clone().into_scalar::<f32>();
    let grads = actor_loss.backward();
    agent.opt_actor.step(cfg.lr.actor, &mut agent.actor, grads);

    // Temperature: min_α −α (log π + H̄), with H̄ = −dim(A) by default.
    if cfg.sac.learn_alpha {
        let target_entropy = cfg.sac.target_entropy.unwrap_or(-(agent.act_dim as f64));
        let temperature = agent.temperature.as_mut().expect("checked above");
        let logp = logp.without_autodiff().add_scalar(target_entropy).mean();
        let loss = -(temperature.log_alpha.val() * logp).mean();
        let grads = loss.backward();
        agent.opt_alpha.step(cfg.lr.alpha, temperature, grads);
    }

    agent.track_targets(cfg.tau);
    UpdateStats {
        critic_loss,
        actor_loss: Some(actor_loss_value),
        aux_loss: None,
        alpha: Some(alpha),
        q_mean,
        td_abs,
    }
}
