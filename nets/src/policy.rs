use crate::{Actor, ActorKind, Ofenet, OfenetConfig, Torso, TorsoConfig, from_rows, to_vec};
use burn::module::Module;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

/// The shape of a policy: enough to rebuild its networks anywhere. It travels inside every
/// weight snapshot, so an actor needs no part of the learner's config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicySpec {
    pub kind: ActorKind,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// `phi_s`'s shape, when the policy acts on OFENet features.
    pub ofenet: Option<OfenetConfig>,
    pub actor: TorsoConfig,
}

impl PolicySpec {
    /// FNV-1a of the spec's JSON: weight snapshots carry it, so a receiver can tell at once
    /// whether they fit the networks it holds.
    pub fn hash(&self) -> u64 {
        apex_proto::fnv1a(serde_json::to_string(self).unwrap_or_default().as_bytes())
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error("weights: {0}")]
    Weights(String),
    #[error("weights carry no readable policy spec: {0}")]
    Spec(String),
}

/// The tensors of a [`Policy`] under the names of one safetensors file (`phi_s.*`, `actor.*`).
#[derive(Module, Debug)]
struct PolicyNets {
    phi_s: Option<Torso>,
    actor: Actor,
}

const SPEC_KEY: &str = "apex_policy_spec";

/// The inference path: OFENet's `phi_s` (eval-mode BatchNorm) and the actor, no autodiff.
/// Everything an actor process needs to turn observations into actions.
#[derive(Clone, Debug)]
pub struct Policy {
    /// As trained: what [`Policy::to_bytes`] writes.
    phi_s: Option<Torso>,
    /// The same map with BatchNorm folded in ([`Torso::folded`]): what [`Policy::act`] runs.
    features: Option<Torso>,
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
        let phi_s = ofenet.map(|o| o.phi_s.valid());
        Self {
            features: phi_s.as_ref().map(Torso::folded),
            phi_s,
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

    /// The weights as a safetensors file in memory, with `spec` in its metadata.
    pub fn to_bytes(&self, spec: &PolicySpec) -> Result<Vec<u8>, PolicyError> {
        let json = serde_json::to_string(spec).map_err(|e| PolicyError::Spec(e.to_string()))?;
        let mut store = SafetensorsStore::from_bytes(None).metadata(SPEC_KEY, json);
        let nets = PolicyNets {
            phi_s: self.phi_s.clone(),
            actor: self.actor.clone(),
        };
        nets.save_into(&mut store)
            .map_err(|e| PolicyError::Weights(e.to_string()))?;
        store
            .get_bytes()
            .map_err(|e| PolicyError::Weights(e.to_string()))
    }

    /// Rebuilds a policy from [`Policy::to_bytes`]; every tensor must fit the spec it carries.
    /// Takes the bytes by value: the loader keeps them, so a caller holding a borrowed
    /// snapshot makes the one copy here.
    pub fn from_bytes(bytes: Vec<u8>, device: &Device) -> Result<(Self, PolicySpec), PolicyError> {
        let spec = read_spec(&bytes)?;
        let phi_s = spec
            .ofenet
            .as_ref()
            .map(|o| o.branch().init(spec.obs_dim, device));
        let z_s = phi_s.as_ref().map_or(spec.obs_dim, Torso::out_dim);
        let actor = Actor::new(spec.kind, z_s, spec.act_dim, &spec.actor, device);
        let mut nets = PolicyNets { phi_s, actor };
        let mut store = SafetensorsStore::from_bytes(Some(bytes));
        let applied = nets
            .load_from(&mut store)
            .map_err(|e| PolicyError::Weights(e.to_string()))?;
        if !applied.missing.is_empty() || !applied.errors.is_empty() || !applied.unused.is_empty() {
            return Err(PolicyError::Weights(format!(
                "do not fit their spec (missing {:?}, unused {:?}, errors {:?})",
                applied.missing.iter().map(|m| &m.0).collect::<Vec<_>>(),
                applied.unused,
                applied.errors
            )));
        }
        let policy = Self {
            features: nets.phi_s.as_ref().map(Torso::folded),
            phi_s: nets.phi_s,
            actor: nets.actor,
            device: device.clone(),
        };
        Ok((policy, spec))
    }

    fn features(&self, obs: &[f32]) -> Tensor<2> {
        let n = obs.len() / self.obs_dim();
        let x = from_rows(obs, n, self.obs_dim(), &self.device);
        match &self.features {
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

fn read_spec(bytes: &[u8]) -> Result<PolicySpec, PolicyError> {
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| PolicyError::Weights(e.to_string()))?;
    let json = meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get(SPEC_KEY))
        .ok_or_else(|| PolicyError::Spec(format!("no {SPEC_KEY} in the metadata")))?;
    serde_json::from_str(json).map_err(|e| PolicyError::Spec(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Activation, Arch};

    #[test]
    fn weights_round_trip_through_bytes_to_identical_actions() {
        let device = Device::flex();
        device.seed(3);
        let ofenet = OfenetConfig {
            layers: 2,
            total_units: 8,
            ..OfenetConfig::default()
        };
        let torso = TorsoConfig {
            arch: Arch::Densenet,
            units: 16,
            layers: 2,
            activation: Activation::Relu,
            batch_norm: false,
        };
        let o = ofenet.init(3, 1, &device);
        let actor = Actor::new(ActorKind::Gaussian, o.z_s_dim(), 1, &torso, &device);
        let policy = Policy::new(Some(&o), &actor);
        let spec = PolicySpec {
            kind: ActorKind::Gaussian,
            obs_dim: 3,
            act_dim: 1,
            ofenet: Some(ofenet),
            actor: torso,
        };
        let bytes = policy.to_bytes(&spec).unwrap();
        let (back, got) = Policy::from_bytes(bytes, &device).unwrap();
        assert_eq!(got, spec);
        let obs = [0.1, -0.5, 2.0, 1.0, 0.0, -3.0];
        assert_eq!(back.act(&obs, None), policy.act(&obs, None));
        assert_eq!(
            back.act(&obs, Some(&[0.3, -1.0])),
            policy.act(&obs, Some(&[0.3, -1.0]))
        );
        // Other networks, or no spec at all, are refused by name.
        let mut other = spec.clone();
        other.actor.units = 8;
        let wrong = policy.to_bytes(&other).unwrap();
        assert!(Policy::from_bytes(wrong, &device).is_err());
        assert!(Policy::from_bytes(b"garbage".to_vec(), &device).is_err());
    }
}
