//! One SAC update (Haarnoja et al. 2018) on OFENet features: critics, actor, temperature,
//! targets. Both losses read the parameters from before this update, as SpinningUp's TF1 SAC
//! does (one `sess.run` computes `pi_loss` and `value_loss`): the actor's Q is the critics'
//! before their step, the critics' a' ~ π the actor's before its step. So the two steps are
//! independent, and with `parallel` they run at once on two of the learner's threads, where
//! the serial parts of one fill the other's gaps; the result is the same either way.

use crate::config::LearnerConfig;
use crate::features::FeatureView;
use crate::rl::{BatchTensors, Rl, UpdateStats, critic_step};
use apex_nets::burn::module::Module;

pub fn update(
    agent: &mut Rl,
    cfg: &LearnerConfig,
    t: &BatchTensors,
    f: &FeatureView,
    parallel: bool,
) -> UpdateStats {
    let gamma = cfg.gamma;
    let temperature = agent
        .temperature
        .as_ref()
        .expect("a SAC agent has a temperature");
    let log_alpha = temperature.log_alpha.val().without_autodiff();
    let alpha = log_alpha.exp().into_scalar::<f32>();
    let z_s = f.z_s(t.s.clone());
    let (eps_next, eps) = (agent.randn(t.n), agent.randn(t.n));
    let (actor_before, critic_before) = (agent.actor.valid(), agent.critic.valid());
    let Rl {
        act_dim,
        actor,
        critic,
        critic_target,
        temperature,
        opt_actor,
        opt_critic,
        opt_alpha,
        ..
    } = &mut *agent;

    // Critics: y = r + γ (1 − d) (min_i Q̄_i(z_sa', a') − α log π(a'|s')), a' ~ π(·|s') (eq. 3.3).
    let critics = || {
        let z_sa = f.z_sa(z_s.clone(), t.a.clone());
        let z_s_next = f.target_z_s(t.s_next.clone());
        let (a_next, logp_next) = actor_before.sample(z_s_next.clone(), eps_next);
        // Let go of the snapshot, so the actor's Adam step can update its weights in place.
        drop(actor_before);
        let q_next = critic_target.min_q(f.target_z_sa(z_s_next, a_next));
        let v_next = q_next - logp_next.mul_scalar(alpha);
        let y = t.r.clone() + t.not_done.clone() * v_next.mul_scalar(gamma);
        critic_step(critic, opt_critic, cfg, z_sa, y, t.w.as_ref())
    };

    // Actor: min E[α log π(a|s) − min_i Q_i(z_sa(s, a))], a = tanh(μ + σ ε); critics and OFENet
    // are frozen snapshots, so only the actor's weights get gradients.
    let actor_and_temperature = || {
        let (a, logp) = actor.sample(z_s.clone(), eps);
        let q = critic_before.min_q(f.z_sa(z_s.clone(), a));
        let actor_loss = (logp.clone().mul_scalar(alpha) - q).mean();
        let actor_loss_value = actor_loss.clone().into_scalar::<f32>();
        let grads = actor_loss.backward();
        // Likewise for the critics' Adam step, once the backward pass no longer reads them.
        drop(critic_before);
        opt_actor.step(cfg.lr.actor, actor, grads);

        // Temperature: min_α −α (log π + H̄), with H̄ = −dim(A) by default.
        if cfg.sac.learn_alpha {
            let target_entropy = cfg.sac.target_entropy.unwrap_or(-(*act_dim as f64));
            let temperature = temperature.as_mut().expect("checked above");
            let logp = logp.without_autodiff().add_scalar(target_entropy).mean();
            let loss = -(temperature.log_alpha.val() * logp).mean();
            let grads = loss.backward();
            opt_alpha.step(cfg.lr.alpha, temperature, grads);
        }
        actor_loss_value
    };

    let ((critic_loss, q_mean, td_abs), actor_loss) = match parallel {
        true => rayon::join(critics, actor_and_temperature),
        false => (critics(), actor_and_temperature()),
    };
    agent.track_targets(cfg.tau);
    UpdateStats {
        critic_loss,
        actor_loss: Some(actor_loss),
        aux_loss: None,
        alpha: Some(alpha),
        q_mean,
        td_abs,
    }
}
