use crate::{Actor, ActorKind, Ofenet, Torso, from_rows, to_vec};
use burn::module::Module;
use burn::tensor::{Device, Tensor};

/// The inference path: OFENet's `phi_s` (eval-mode BatchNorm) and the actor, no autodiff.
/// Everything an actor process needs to turn observations into actions.
#[derive(Clone, Debug)]
pub struct Policy {
    phi_s: Option<Torso>,
    actor: Actor,
    device: Device,
}

impl Policy {
    /// Snapshots the given networks for inference.
    pub fn new(ofenet: Option<&Ofenet>, actor: &Actor) -> Self {
        let actor = actor.valid();
        let device = actor
            .devices()
            .into_iter()
            .next()
            .unwrap_or_else(Device::flex);
        Self {
            phi_s: ofenet.map(|o| o.phi_s.valid()),
            actor,
            device,
        }
    }

    pub fn obs_dim(&self) -> usize {
        self.phi_s
            .as_ref()
            .map_or(self.actor.in_dim(), Torso::in_dim)
    }

    pub fn act_dim(&self) -> usize {
        self.actor.act_dim()
    }

    pub fn kind(&self) -> ActorKind {
        self.actor.kind()
    }

    fn features(&self, obs: &[f32]) -> Tensor<2> {
        let n = obs.len() / self.obs_dim();
        let x = from_rows(obs, n, self.obs_dim(), &self.device);
        match &self.phi_s {
            Some(phi_s) => phi_s.forward(x),
            None => x,
        }
    }

    /// Actions in `[-1, 1]` for `n` observations (row-major, `n × obs_dim`). `eps` (`n ×
    /// act_dim`, standard normal) samples the Gaussian policy; `None` gives the greedy
    /// action `tanh(μ)`, as does any `eps` for a deterministic actor.
    pub fn act(&self, obs: &[f32], eps: Option<&[f32]>) -> Vec<f32> {
        let z = self.features(obs);
        match (self.actor.kind(), eps) {
            (ActorKind::Gaussian, Some(eps)) => {
                let n = eps.len() / self.act_dim();
                let eps = from_rows(eps, n, self.act_dim(), &self.device);
                to_vec(self.actor.sample(z, eps).0)
            }
            _ => to_vec(self.actor.mean_action(z)),
        }
    }
}
