//! One TD3 update (Fujimoto et al. 2018) on OFENet features: clipped double Q with target
//! policy smoothing every step; actor and targets every `policy_delay` steps.

use crate::config::LearnerConfig;
use crate::features::FeatureView;
use crate::rl::{BatchTensors, Rl, UpdateStats, critic_step};

/// `grad_steps`: updates done before this one (the actor's delay counts them).
pub fn update(
    agent: &mut Rl,
    cfg: &LearnerConfig,
    t: &BatchTensors,
    f: &FeatureView,
    grad_steps: u64,
) -> UpdateStats {
    let c = cfg.td3.clone();
    let gamma = cfg.gamma;

    // Critics: y = r + γ (1 − d) min_i Q̄_i(s', clip(μ̄(s') + clip(ε, −c, c), −1, 1)).
    let z_s = f.z_s(t.s.clone());
    let z_sa = f.z_sa(z_s.clone(), t.a.clone());
    let z_s_next = f.target_z_s(t.s_next.clone());
    let noise = agent
        .randn(t.n)
        .mul_scalar(c.policy_noise)
        .clamp(-c.noise_clip, c.noise_clip);
    let actor_target = agent
        .actor_target
        .as_ref()
        .expect("a TD3 agent has a target actor");
    let a_next = (actor_target.mean_action(z_s_next.clone()) + noise).clamp(-1.0, 1.0);
    let q_next = agent.critic_target.min_q(f.target_z_sa(z_s_next, a_next));
    let y = t.r.clone() + t.not_done.clone() * q_next.mul_scalar(gamma);
    let (critic_loss, q_mean, td_abs) = critic_step(
        &mut agent.critic,
        &mut agent.opt_critic,
        cfg,
        z_sa,
        y,
        t.w.as_ref(),
    );

    // Delayed actor: max_φ Q1(s, μ_φ(s)), then targets.
    let mut actor_loss = None;
    if (grad_steps + 1).is_multiple_of(c.policy_delay as u64) {
        use apex_nets::burn::module::Module;
        let critic = agent.critic.valid();
        let a = agent.actor.mean_action(z_s.clone());
        let (q1, _) = critic.forward(f.z_sa(z_s, a));
        let loss = -q1.mean();
        actor_loss = Some(loss.clone().into_scalar::<f32>());
        let grads = loss.backward();
        agent.opt_actor.step(cfg.lr.actor, &mut agent.actor, grads);
        agent.track_targets(cfg.tau);
    }
    UpdateStats {
        critic_loss,
        actor_loss,
        aux_loss: None,
        alpha: None,
        q_mean,
        td_abs,
    }
}
