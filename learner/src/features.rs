//! What the agent sees: OFENet features `z_s`, `z_sa` (thesis §2.3), or the raw `s` and `[s, a]`
//! when OFENet is off.

use crate::adam::{Adam, AdamConfig};
use apex_nets::burn::module::Module;
use apex_nets::burn::tensor::{Device, Tensor};
use apex_nets::{Ofenet, OfenetConfig, polyak, stable_ids};

/// OFENet with its own Adam and optional target network. RL losses never reach it: the agent
/// only ever sees [`FeatureView`] snapshots.
pub struct Features {
    pub(crate) ofenet: Option<Ofenet>,
    /// Eval-mode snapshot tracking `ofenet` with Polyak rate `tau`.
    pub(crate) target: Option<Ofenet>,
    pub(crate) optim: Adam,
    lr: f64,
    tau: Option<f64>,
}

/// Parameter-id range of OFENet (see [`stable_ids`]).
pub(crate) const OFENET_IDS: u64 = 1 << 40;

impl Features {
    pub fn new(
        cfg: Option<&OfenetConfig>,
        obs_dim: usize,
        act_dim: usize,
        lr: f64,
        device: &Device,
    ) -> Self {
        let ofenet = cfg.map(|c| stable_ids(c.init(obs_dim, act_dim, device), OFENET_IDS));
        let tau = cfg.and_then(|c| c.target_tau);
        Self {
            target: tau.and(ofenet.as_ref().map(Module::valid)),
            ofenet,
            optim: Adam::new(AdamConfig::default()),
            lr,
            tau,
        }
    }

    /// One step on the auxiliary loss (BatchNorm in train mode); `None` without OFENet.
    pub fn aux_step(&mut self, s: &Tensor<2>, a: &Tensor<2>, s_next: &Tensor<2>) -> Option<f32> {
        let ofenet = self.ofenet.as_mut()?;
        let loss = ofenet.aux_loss(s.clone(), a.clone(), s_next.clone());
        let value = loss.clone().into_scalar::<f32>();
        self.optim.step(self.lr, ofenet, loss.backward());
        if let (Some(target), Some(tau)) = (self.target.take(), self.tau) {
            self.target = Some(polyak(target, ofenet, tau));
        }
        Some(value)
    }

    /// Eval-mode, gradient-free snapshots for one RL update, BatchNorm folded into the layers.
    pub fn view(&self) -> FeatureView {
        FeatureView {
            online: self.ofenet.as_ref().map(|o| o.valid().folded()),
            target: self.target.as_ref().map(Ofenet::folded),
        }
    }

    pub fn ofenet(&self) -> Option<&Ofenet> {
        self.ofenet.as_ref()
    }
}

/// Frozen feature maps. Gradients still flow *through* them to their inputs (the actor's
/// action), never into their weights.
pub struct FeatureView {
    online: Option<Ofenet>,
    target: Option<Ofenet>,
}

impl FeatureView {
    pub fn z_s(&self, s: Tensor<2>) -> Tensor<2> {
        match &self.online {
            Some(o) => o.z_s(s),
            None => s,
        }
    }

    pub fn z_sa(&self, z_s: Tensor<2>, a: Tensor<2>) -> Tensor<2> {
        match &self.online {
            Some(o) => o.z_sa(z_s, a),
            None => Tensor::cat(vec![z_s, a], 1),
        }
    }

    /// Features for bootstrap targets: the target OFENet where there is one (chapter 3).
    pub fn target_z_s(&self, s: Tensor<2>) -> Tensor<2> {
        match &self.target {
            Some(t) => t.z_s(s),
            None => self.z_s(s),
        }
    }

    pub fn target_z_sa(&self, z_s: Tensor<2>, a: Tensor<2>) -> Tensor<2> {
        match &self.target {
            Some(t) => t.z_sa(z_s, a),
            None => self.z_sa(z_s, a),
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use crate::{Agent, LearnerConfig};
    use apex_envs::{VecEnv, make};
    use apex_nets::burn::tensor::Device;
    use apex_proto::Batch;
    use apex_replay::ReplayBuffer;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    /// The learner's keys of the embedded Pendulum-v1 preset: small networks.
    pub(crate) fn pendulum_config() -> LearnerConfig {
        toml::from_str(include_str!("../../run/presets/Pendulum-v1.toml")).unwrap()
    }

    /// Random-policy Pendulum transitions, as the thesis collects for the auxiliary score.
    pub(crate) fn pendulum_replay(steps: usize) -> ReplayBuffer {
        let mut envs = VecEnv::new(4, 0, || make("Pendulum-v1")).unwrap();
        let mut replay = ReplayBuffer::new(steps * 4, 3, 1).unwrap();
        let mut rng = StdRng::seed_from_u64(0);
        for _ in 0..steps {
            let obs = envs.obs().to_vec();
            let unit: Vec<f32> = (0..4).map(|_| rng.random_range(-1.0..1.0)).collect();
            let torque: Vec<f32> = unit.iter().map(|u| 2.0 * u).collect();
            let s = envs.step(&torque).unwrap();
            replay
                .insert_batch(&apex_proto::Transitions {
                    obs: &obs,
                    action: &unit,
                    reward: &s.reward,
                    next_obs: &s.next_obs,
                    // Pendulum never terminates; a time limit is not a terminal state.
                    terminated: &[0; 4],
                    truncated: &s.truncated,
                })
                .unwrap();
        }
        replay
    }

    #[test]
    fn aux_loss_falls_on_pendulum_data() {
        let cfg = pendulum_config();
        let mut agent = Agent::new(&cfg, 3, 1, Device::flex());
        let replay = pendulum_replay(500);
        let (mut rng, mut batch) = (StdRng::seed_from_u64(1), Batch::default());
        let mut losses = Vec::new();
        for _ in 0..400 {
            replay.sample(128, &mut rng, &mut batch).unwrap();
            losses.push(agent.aux_update(&batch).unwrap());
        }
        let first: f32 = losses[..20].iter().sum::<f32>() / 20.0;
        let last: f32 = losses[380..].iter().sum::<f32>() / 20.0;
        assert!(last < 0.2 * first, "aux loss {first} -> {last}");
    }
}
