//! Every network and optimiser of one agent, and one update end to end: batch upload, the
//! OFENet step and SAC or TD3 on the part of the agent they change ([`crate::rl`]).

use crate::adam::{Adam, AdamConfig};
use crate::config::LearnerConfig;
use crate::features::{FeatureView, Features};
use crate::rl::Rl;
pub use crate::rl::{BatchTensors, Temperature, UpdateStats};
use crate::srank::srank;
use apex_nets::burn::module::{Module, ModuleVisitor, Param};
use apex_nets::burn::tensor::{Device, Tensor};
use apex_nets::{Actor, ActorKind, Policy, PolicySpec, TwinCritic, from_rows, stable_ids, to_vec};
use apex_proto::Algo;
use apex_proto::Batch;
use rand::SeedableRng;
use rand::rngs::StdRng;
use std::sync::Arc;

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
    pub(crate) features: Features,
    /// The actor, critics and temperature with their optimisers: what SAC and TD3 update.
    pub(crate) rl: Rl,
    /// The threads updates run on (`LearnerConfig::threads`): large GEMMs, Adam and Polyak steps
    /// split over it, and inside it the caller is itself a worker, so a split op does not wait
    /// for a sleeping thread to wake. `None` when the networks are too small for any op to
    /// split: then handing each update to the pool costs more than it could gain (Pendulum's
    /// preset: 45 s instead of 39 s).
    pub(crate) pool: Option<Arc<rayon::ThreadPool>>,
    /// RL updates done (OFENet pre-training steps not counted).
    pub grad_steps: u64,
    /// OFENet auxiliary steps done, pre-training included.
    pub aux_steps: u64,
}

impl Agent {
    /// Fresh networks for `obs_dim`/`act_dim`, initialised from `cfg.seed`.
    pub fn new(cfg: &LearnerConfig, obs_dim: usize, act_dim: usize, data: Device) -> Self {
        if !apex_nets::keep_freed_memory() {
            tracing::warn!("the heap returns freed memory to the kernel: updates run slower");
        }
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
        let rl = Rl {
            act_dim,
            data,
            actor_target: (cfg.algo == Algo::Td3).then(|| actor.valid()),
            critic_target: critic.valid(),
            actor,
            critic,
            temperature,
            opt_actor: Adam::new(AdamConfig::default()),
            opt_critic: Adam::new(AdamConfig::default()),
            opt_alpha: Adam::new(AdamConfig::default()),
            rng: StdRng::seed_from_u64(cfg.seed ^ 0x5eed_a9e7),
        };
        Self {
            obs_dim,
            act_dim,
            features,
            rl,
            pool: splits(cfg.batch_size, largest.0).then(|| thread_pool(cfg.threads)),
            grad_steps: 0,
            aux_steps: 0,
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
        Policy::new(self.features.ofenet(), &self.rl.actor)
    }

    /// The shape of [`Agent::policy`], sent with its weights.
    pub fn policy_spec(&self) -> PolicySpec {
        self.cfg.policy_spec(self.obs_dim, self.act_dim)
    }

    pub(crate) fn tensors(&self, b: &Batch, weights: Option<&[f32]>) -> BatchTensors {
        let (n, d, a) = (b.n, self.obs_dim, self.act_dim);
        let dev = &self.rl.data;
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

    /// One OFENet step and one RL step on the same batch (the thesis' Algorithm 1). With
    /// `concurrent_aux` (and a learner pool) the two run at once on two threads: the RL step
    /// then reads the features OFENet had before this batch's aux step, one aux step behind
    /// Algorithm 1's order, which makes the two steps independent.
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
        let (cfg, grad_steps, parallel) = (&self.cfg, self.grad_steps, self.pool.is_some());
        let (aux_loss, mut stats) = match cfg.concurrent_aux && parallel {
            true => {
                let view = self.features.view();
                let (features, rl) = (&mut self.features, &mut self.rl);
                rayon::join(
                    || features.aux_step(&t.s, &t.a, &t.s_next),
                    || rl_step(rl, cfg, &t, &view, grad_steps, parallel),
                )
            }
            false => {
                let aux_loss = self.features.aux_step(&t.s, &t.a, &t.s_next);
                let view = self.features.view();
                let stats = rl_step(&mut self.rl, cfg, &t, &view, grad_steps, parallel);
                (aux_loss, stats)
            }
        };
        self.aux_steps += u64::from(aux_loss.is_some());
        stats.aux_loss = aux_loss;
        self.grad_steps += 1;
        stats
    }

    /// `srank_δ` of `Q1`'s penultimate features on this batch (thesis §3.3.1).
    pub fn srank(&self, batch: &Batch) -> usize {
        let t = self.tensors(batch, None);
        let view = self.features.view();
        let phi = self
            .rl
            .critic
            .valid()
            .features(view.z_sa(view.z_s(t.s), t.a));
        let [n, d] = phi.dims();
        srank(&to_vec(phi), n, d, self.cfg.srank_delta)
    }

    /// The Adam states, in the order of [`OPTIMISERS`].
    pub(crate) fn optimizers(&self) -> [&Adam; 4] {
        [
            &self.features.optim,
            &self.rl.opt_actor,
            &self.rl.opt_critic,
            &self.rl.opt_alpha,
        ]
    }

    pub(crate) fn optimizers_mut(&mut self) -> [&mut Adam; 4] {
        [
            &mut self.features.optim,
            &mut self.rl.opt_actor,
            &mut self.rl.opt_critic,
            &mut self.rl.opt_alpha,
        ]
    }

    pub(crate) fn nets(&self) -> Nets {
        Nets {
            ofenet: self.features.ofenet.clone(),
            ofenet_target: self.features.target.clone(),
            actor: self.rl.actor.clone(),
            actor_target: self.rl.actor_target.clone(),
            critic: self.rl.critic.clone(),
            critic_target: self.rl.critic_target.clone(),
            temperature: self.rl.temperature.clone(),
        }
    }

    pub(crate) fn set_nets(&mut self, nets: Nets) {
        self.features.ofenet = nets.ofenet;
        self.features.target = nets.ofenet_target;
        self.rl.actor = nets.actor;
        self.rl.actor_target = nets.actor_target;
        self.rl.critic = nets.critic;
        self.rl.critic_target = nets.critic_target;
        self.rl.temperature = nets.temperature;
    }
}

/// The RL half of an update: SAC's or TD3's, on the features of `view`; `parallel` when it
/// runs in the learner's pool.
fn rl_step(
    rl: &mut Rl,
    cfg: &LearnerConfig,
    t: &BatchTensors,
    view: &FeatureView,
    grad_steps: u64,
    parallel: bool,
) -> UpdateStats {
    match cfg.algo {
        Algo::Sac => crate::sac::update(rl, cfg, t, view, parallel),
        Algo::Td3 => crate::td3::update(rl, cfg, t, view, grad_steps),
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
