//! The networks and optimisers of one agent, and the pieces SAC and TD3 share: batch upload,
//! the critic regression step and target tracking.

use crate::adam::{Adam, AdamConfig};
use crate::config::LearnerConfig;
use crate::features::Features;
use crate::srank::srank;
use apex_nets::burn::module::{Module, ModuleVisitor, Param};
use apex_nets::burn::tensor::{Device, Tensor};
use apex_nets::{
    Actor, ActorKind, Policy, PolicySpec, TwinCritic, from_rows, polyak, stable_ids, to_vec,
};
use apex_proto::Algo;
use apex_replay::Batch;
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, StandardNormal};
use serde::Serialize;
use std::sync::Arc;

/// SAC's temperature, `α = exp(log_alpha)`, as a module so Adam and checkpoints treat it like
/// any other parameter.
#[derive(Module, Debug)]
pub struct Temperature {
    pub log_alpha: Param<Tensor<1>>,
}

/// Every network of an agent, grouped so one `safetensors` file holds them all under their
/// field names (`actor.torso.layers.0.weight`, …). Targets are eval-mode snapshots.
#[derive(Module, Debug)]
pub struct Nets {
    pub ofenet: Option<apex_nets::Ofenet>,
    pub ofenet_target: Option<apex_nets::Ofenet>,
    pub actor: Actor,
    pub actor_target: Option<Actor>,
    pub critic: TwinCritic,
    pub critic_target: TwinCritic,
    pub temperature: Option<Temperature>,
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

/// Names of the agent's optimisers, as their checkpoint files are named.
pub(crate) const OPTIMISERS: [&str; 4] = ["ofenet", "actor", "critic", "alpha"];

// Parameter-id ranges (see `stable_ids`): each network keeps its ids across processes.
const ACTOR_IDS: u64 = 2 << 40;
const CRITIC_IDS: u64 = 3 << 40;
const TEMPERATURE_IDS: u64 = 4 << 40;

pub struct Agent {
    pub(crate) cfg: LearnerConfig,
    pub(crate) obs_dim: usize,
    pub(crate) act_dim: usize,
    /// Plain device for data; parameters live on its autodiff twin.
    pub(crate) data: Device,
    pub(crate) features: Features,
    pub(crate) actor: Actor,
    pub(crate) actor_target: Option<Actor>,
    pub(crate) critic: TwinCritic,
    pub(crate) critic_target: TwinCritic,
    pub(crate) temperature: Option<Temperature>,
    pub(crate) opt_actor: Adam,
    pub(crate) opt_critic: Adam,
    pub(crate) opt_alpha: Adam,
    pub(crate) rng: StdRng,
    /// The threads updates run on (`LearnerConfig::threads`): large GEMMs, Adam and Polyak steps
    /// split over it, and inside it the caller is itself a worker, so a split op does not wait
    /// for a sleeping thread to wake. `None` when the networks are too small for any op to
    /// split: then handing each update to the pool costs more than it could gain (Pendulum's
    /// preset: 45 s instead of 39 s).
    pool: Option<Arc<rayon::ThreadPool>>,
    /// RL updates done (OFENet pre-training steps not counted).
    pub grad_steps: u64,
    /// OFENet auxiliary steps done, pre-training included.
    pub aux_steps: u64,
}

impl Agent {
    /// Fresh networks for `obs_dim`/`act_dim`, initialised from `cfg.seed`.
    pub fn new(cfg: &LearnerConfig, obs_dim: usize, act_dim: usize, data: Device) -> Self {
        data.seed(cfg.seed);
        let dev = data.clone().autodiff();
        let ofe_cfg = cfg.use_ofenet.then_some(&cfg.ofenet);
        let features = Features::new(ofe_cfg, obs_dim, act_dim, cfg.lr.ofenet, &dev);
        let (zs, zsa) = match ofe_cfg {
            Some(o) => (o.z_s_dim(obs_dim), o.z_sa_dim(obs_dim, act_dim)),
            None => (obs_dim, obs_dim + act_dim),
        };
        let kind = ActorKind::from(cfg.algo);
        let actor = stable_ids(Actor::new(kind, zs, act_dim, &cfg.actor, &dev), ACTOR_IDS);
        let critic = stable_ids(TwinCritic::new(zsa, &cfg.critic, &dev), CRITIC_IDS);
        let temperature = (cfg.algo == Algo::Sac).then(|| {
            let log_alpha = Tensor::<1>::from_floats([cfg.sac.initial_alpha.ln() as f32], &dev);
            stable_ids(
                Temperature {
                    log_alpha: Param::from_tensor(log_alpha),
                },
                TEMPERATURE_IDS,
            )
        });
        let mut largest = Largest(0);
        actor.visit(&mut largest);
        critic.visit(&mut largest);
        if let Some(o) = &features.ofenet {
            o.visit(&mut largest);
        }
        Self {
            obs_dim,
            act_dim,
            features,
            actor_target: (cfg.algo == Algo::Td3).then(|| actor.valid()),
            critic_target: critic.valid(),
            actor,
            critic,
            temperature,
            opt_actor: Adam::new(AdamConfig::default()),
            opt_critic: Adam::new(AdamConfig::default()),
            opt_alpha: Adam::new(AdamConfig::default()),
            rng: StdRng::seed_from_u64(cfg.seed ^ 0x5eed_a9e7),
            pool: splits(cfg.batch_size, largest.0).then(|| thread_pool(cfg.threads)),
            grad_steps: 0,
            aux_steps: 0,
            data,
            cfg: cfg.clone(),
        }
    }

    pub fn config(&self) -> &LearnerConfig {
        &self.cfg
    }

    pub fn uses_ofenet(&self) -> bool {
        self.features.ofenet.is_some()
    }

    /// The inference snapshot actors act with.
    pub fn policy(&self) -> Policy {
        Policy::new(self.features.ofenet(), &self.actor)
    }

    /// The shape of [`Agent::policy`], sent with its weights.
    pub fn policy_spec(&self) -> PolicySpec {
        self.cfg.policy_spec(self.obs_dim, self.act_dim)
    }

    pub(crate) fn tensors(&self, b: &Batch, weights: Option<&[f32]>) -> BatchTensors {
        let (n, d, a) = (b.n, self.obs_dim, self.act_dim);
        let dev = &self.data;
        let not_done: Vec<f32> = b.done.iter().map(|d| 1.0 - d).collect();
        BatchTensors {
            n,
            s: from_rows(&b.obs, n, d, dev),
            a: from_rows(&b.action, n, a, dev),
            r: from_rows(&b.reward, n, 1, dev),
            s_next: from_rows(&b.next_obs, n, d, dev),
            not_done: from_rows(&not_done, n, 1, dev),
            w: weights.map(|w| from_rows(w, n, 1, dev)),
        }
    }

    /// Standard normal noise, `n × act_dim`, from the agent's own generator.
    pub(crate) fn randn(&mut self, n: usize) -> Tensor<2> {
        let v: Vec<f32> = (0..n * self.act_dim)
            .map(|_| StandardNormal.sample(&mut self.rng))
            .collect();
        from_rows(&v, n, self.act_dim, &self.data)
    }

    /// One OFENet auxiliary step alone (pre-training).
    pub fn aux_update(&mut self, batch: &Batch) -> Option<f32> {
        self.on_pool(|a| a.aux_update_here(batch))
    }

    /// Runs `f` on the learner's pool when it has one.
    fn on_pool<R: Send>(&mut self, f: impl FnOnce(&mut Self) -> R + Send) -> R {
        match self.pool.clone() {
            Some(pool) => pool.install(|| f(self)),
            None => f(self),
        }
    }

    fn aux_update_here(&mut self, batch: &Batch) -> Option<f32> {
        let t = self.tensors(batch, None);
        let loss = self.features.aux_step(&t.s, &t.a, &t.s_next);
        self.aux_steps += u64::from(loss.is_some());
        loss
    }

    /// One OFENet step then one RL step on the same batch, as the thesis' Algorithm 1.
    pub fn update(&mut self, batch: &Batch) -> UpdateStats {
        self.update_weighted(batch, None)
    }

    /// [`Agent::update`] on a prioritized batch: the critic loss of each row is scaled by its
    /// importance weight (Schaul et al. 2016), and `td_abs` holds its new priority.
    pub fn update_weighted(&mut self, batch: &Batch, weights: Option<&[f32]>) -> UpdateStats {
        self.on_pool(|a| a.update_here(batch, weights))
    }

    fn update_here(&mut self, batch: &Batch, weights: Option<&[f32]>) -> UpdateStats {
        let t = self.tensors(batch, weights);
        let aux_loss = self.features.aux_step(&t.s, &t.a, &t.s_next);
        self.aux_steps += u64::from(aux_loss.is_some());
        let view = self.features.view();
        let mut stats = match self.cfg.algo {
            Algo::Sac => crate::sac::update(self, &t, &view),
            Algo::Td3 => crate::td3::update(self, &t, &view),
        };
        stats.aux_loss = aux_loss;
        self.grad_steps += 1;
        stats
    }

    /// `min_θ Σ_i w (Q_i(z_sa) − y)²` for both critics (eq. 3.2, without the ½; `w` = 1 unless
    /// the batch is prioritized); returns the loss, the mean of `Q1` and `|Q1 − y|` per row.
    pub(crate) fn critic_step(
        &mut self,
        z_sa: Tensor<2>,
        y: Tensor<2>,
        w: Option<&Tensor<2>>,
    ) -> (f32, f32, Vec<f32>) {
        let (q1, q2) = self.critic.forward(z_sa);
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
        self.opt_critic
            .step(self.cfg.lr.critic, &mut self.critic, grads);
        (value, q_mean, td_abs)
    }

    /// Target critics (and TD3's target actor) follow the online ones.
    pub(crate) fn track_targets(&mut self) {
        let tau = self.cfg.tau;
        // Moved through, not cloned, so `polyak` updates the targets' buffers in place.
        replace_with::replace_with_or_abort(&mut self.critic_target, |t| {
            polyak(t, &self.critic, tau)
        });
        if let Some(t) = self.actor_target.take() {
            self.actor_target = Some(polyak(t, &self.actor, tau));
        }
    }

    /// `srank_δ` of `Q1`'s penultimate features on this batch (thesis §3.3.1).
    pub fn srank(&self, batch: &Batch) -> usize {
        let t = self.tensors(batch, None);
        let view = self.features.view();
        let phi = self.critic.valid().features(view.z_sa(view.z_s(t.s), t.a));
        let [n, d] = phi.dims();
        srank(&to_vec(phi), n, d, self.cfg.srank_delta)
    }

    /// The Adam states, in the order of [`OPTIMISERS`].
    pub(crate) fn optimizers(&self) -> [&Adam; 4] {
        [
            &self.features.optim,
            &self.opt_actor,
            &self.opt_critic,
            &self.opt_alpha,
        ]
    }

    pub(crate) fn optimizers_mut(&mut self) -> [&mut Adam; 4] {
        [
            &mut self.features.optim,
            &mut self.opt_actor,
            &mut self.opt_critic,
            &mut self.opt_alpha,
        ]
    }

    pub(crate) fn nets(&self) -> Nets {
        Nets {
            ofenet: self.features.ofenet.clone(),
            ofenet_target: self.features.target.clone(),
            actor: self.actor.clone(),
            actor_target: self.actor_target.clone(),
            critic: self.critic.clone(),
            critic_target: self.critic_target.clone(),
            temperature: self.temperature.clone(),
        }
    }

    pub(crate) fn set_nets(&mut self, nets: Nets) {
        self.features.ofenet = nets.ofenet;
        self.features.target = nets.ofenet_target;
        self.actor = nets.actor;
        self.actor_target = nets.actor_target;
        self.critic = nets.critic;
        self.critic_target = nets.critic_target;
        self.temperature = nets.temperature;
    }
}

/// Largest parameter, in values.
struct Largest(usize);

impl ModuleVisitor for Largest {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0 = self.0.max(param.shape().num_elements());
    }
}

/// Whether an update whose largest parameter has `largest` values has an op big enough to
/// split over threads (that layer's GEMM at this batch size, or Adam on its weights).
fn splits(batch: usize, largest: usize) -> bool {
    batch * largest >= apex_nets::PARALLEL_MACS || largest >= 2 * apex_nets::PARALLEL_CHUNK
}

/// A pool of `threads` workers (0 = one per core; `LearnerConfig::validate` bounds it).
fn thread_pool(threads: usize) -> Arc<rayon::ThreadPool> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("apex-learner-{i}"))
        .build()
        .unwrap_or_else(|e| panic!("cannot start the learner's {threads} threads: {e}"));
    Arc::new(pool)
}
