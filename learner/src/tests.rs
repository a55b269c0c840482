//! Properties of one update that the method relies on.

use crate::features::tests::{pendulum_config, pendulum_replay};
use crate::{Agent, sac, td3};
use apex_nets::burn::module::{Module, ModuleVisitor, Param};
use apex_nets::burn::tensor::{Device, Tensor};
use apex_nets::to_vec;
use apex_proto::Algo;
use apex_proto::Batch;
use rand::SeedableRng;
use rand::rngs::StdRng;

struct Flatten(Vec<f32>);

impl ModuleVisitor for Flatten {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.extend(to_vec(param.val()));
    }
}

fn params<M: Module>(m: &M) -> Vec<f32> {
    let mut f = Flatten(Vec::new());
    m.visit(&mut f);
    f.0
}

fn agent_and_batch(algo: Algo) -> (Agent, Batch) {
    let mut cfg = pendulum_config();
    cfg.algo = algo;
    cfg.td3.policy_delay = 1;
    let agent = Agent::new(&cfg, 3, 1, Device::flex());
    let mut batch = Batch::default();
    pendulum_replay(100)
        .sample(64, &mut StdRng::seed_from_u64(2), &mut batch)
        .unwrap();
    (agent, batch)
}

#[test]
fn an_rl_step_leaves_ofenet_alone_and_moves_actor_and_critics() {
    for algo in [Algo::Sac, Algo::Td3] {
        let (mut agent, batch) = agent_and_batch(algo);
        let ofenet = params(agent.features.ofenet().unwrap());
        let (actor, critic) = (params(&agent.rl.actor), params(&agent.rl.critic));
        let t = agent.tensors(&batch, None);
        let view = agent.features.view();
        let stats = match algo {
            Algo::Sac => sac::update(&mut agent.rl, &agent.cfg, &t, &view, false),
            Algo::Td3 => td3::update(&mut agent.rl, &agent.cfg, &t, &view, 0),
        };
        assert!(stats.critic_loss.is_finite() && stats.actor_loss.is_some());
        assert_eq!(params(agent.features.ofenet().unwrap()), ofenet, "{algo:?}");
        assert_ne!(
            params(&agent.rl.actor),
            actor,
            "{algo:?}: actor did not move"
        );
        assert_ne!(
            params(&agent.rl.critic),
            critic,
            "{algo:?}: critics did not move"
        );
    }
}

#[test]
fn the_aux_step_moves_ofenet_only() {
    let (mut agent, batch) = agent_and_batch(Algo::Sac);
    let ofenet = params(agent.features.ofenet().unwrap());
    let (actor, critic) = (params(&agent.rl.actor), params(&agent.rl.critic));
    agent.aux_update(&batch).unwrap();
    assert_ne!(params(agent.features.ofenet().unwrap()), ofenet);
    assert_eq!(
        (params(&agent.rl.actor), params(&agent.rl.critic)),
        (actor, critic)
    );
}

#[test]
fn targets_trail_the_online_critics() {
    let (mut agent, batch) = agent_and_batch(Algo::Sac);
    for _ in 0..5 {
        agent.update(&batch);
    }
    let online = params(&agent.rl.critic);
    let target = params(&agent.rl.critic_target);
    assert_ne!(online, target, "targets must lag");
    let gap: f32 = online.iter().zip(&target).map(|(a, b)| (a - b).abs()).sum();
    assert!(gap.is_finite() && gap > 0.0);
}

#[test]
fn importance_weights_scale_the_critic_loss_and_td_errors_come_back() {
    let (mut plain, batch) = agent_and_batch(Algo::Sac);
    let (mut ones, _) = agent_and_batch(Algo::Sac);
    let (mut zeros, _) = agent_and_batch(Algo::Sac);
    let critic = params(&zeros.rl.critic);
    let a = plain.update(&batch);
    let b = ones.update_weighted(&batch, Some(&vec![1.0; batch.n]));
    assert_eq!(
        params(&plain.rl.critic),
        params(&ones.rl.critic),
        "w = 1 is the plain loss"
    );
    assert_eq!(a.td_abs, b.td_abs);
    assert_eq!(b.td_abs.len(), batch.n);
    assert!(b.td_abs.iter().all(|d| d.is_finite() && *d >= 0.0));
    zeros.update_weighted(&batch, Some(&vec![0.0; batch.n]));
    assert_eq!(
        params(&zeros.rl.critic),
        critic,
        "w = 0 gives the critics no gradient"
    );
}

#[test]
fn the_update_after_a_checkpoint_reload_is_the_update_without_one() {
    // TD3 without target noise: an update draws nothing from the agent's generator (which a
    // checkpoint does not keep), so reloading may change nothing at all.
    let (mut agent, batch) = agent_and_batch(Algo::Td3);
    agent.cfg.td3.policy_noise = 0.0;
    for _ in 0..3 {
        agent.update(&batch);
    }
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("checkpoint");
    let state = crate::checkpoint::TrainState {
        grad_steps: agent.grad_steps,
        aux_steps: agent.aux_steps,
        ..Default::default()
    };
    crate::checkpoint::save(&ckpt, &agent, None, &state).unwrap();
    let cfg = crate::checkpoint::config(&ckpt).unwrap();
    let mut back = crate::checkpoint::load(&ckpt, &cfg, 3, 1, Device::flex())
        .unwrap()
        .agent;
    assert_eq!(back.grad_steps, agent.grad_steps);
    agent.update(&batch);
    back.update(&batch);
    let bits = |v: Vec<f32>| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    for (a, b) in [
        (params(&agent.rl.actor), params(&back.rl.actor)),
        (params(&agent.rl.critic), params(&back.rl.critic)),
        (
            params(&agent.rl.critic_target),
            params(&back.rl.critic_target),
        ),
        (
            params(agent.features.ofenet().unwrap()),
            params(back.features.ofenet().unwrap()),
        ),
    ] {
        assert_eq!(bits(a), bits(b));
    }
}

#[test]
fn a_concurrent_update_is_the_serial_rl_step_on_the_features_from_before_the_aux_step() {
    // Wide enough critics for the learner's pool (the only case the two steps overlap in).
    let mut cfg = pendulum_config();
    cfg.critic.units = 256;
    cfg.batch_size = 256;
    cfg.threads = 2;
    let mut batch = Batch::default();
    pendulum_replay(100)
        .sample(256, &mut StdRng::seed_from_u64(2), &mut batch)
        .unwrap();
    let mut concurrent = Agent::new(&cfg, 3, 1, Device::flex());
    assert!(concurrent.pool.is_some());
    let mut ordered = Agent::new(&cfg, 3, 1, Device::flex());
    for _ in 0..3 {
        concurrent.update(&batch);
        // By hand, one step after the other: the view, the aux step, then the RL step on that
        // view, its critic step before its actor step (the pool runs all three at once).
        let t = ordered.tensors(&batch, None);
        let view = ordered.features.view();
        ordered.features.aux_step(&t.s, &t.a, &t.s_next);
        sac::update(&mut ordered.rl, &ordered.cfg, &t, &view, false);
    }
    let ofenet = |a: &Agent| params(a.features.ofenet().unwrap());
    assert_eq!(ofenet(&concurrent), ofenet(&ordered));
    assert_eq!(params(&concurrent.rl.critic), params(&ordered.rl.critic));
    assert_eq!(params(&concurrent.rl.actor), params(&ordered.rl.actor));
}

#[test]
fn a_damaged_checkpoint_file_is_refused_naming_it_or_restores_the_saved_policy() {
    use crate::checkpoint::{Probe, TrainState, config, load, save};
    use crate::features::tests::pendulum_replay;
    use proptest::prelude::*;
    let (agent, batch) = agent_and_batch(Algo::Sac);
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("checkpoint");
    let obs = batch.obs[..8 * 3].to_vec();
    let actions = agent.policy().act(&obs, None);
    let state = TrainState {
        probe: Probe { obs, actions },
        ..Default::default()
    };
    save(&ckpt, &agent, Some(&pendulum_replay(20)), &state).unwrap();
    let mut files: Vec<_> = std::fs::read_dir(&ckpt)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    assert_eq!(files.len(), 8, "{files:?}");
    let originals: Vec<Vec<u8>> = files.iter().map(|f| std::fs::read(f).unwrap()).collect();
    // Loads the checkpoint with file `f` holding `bytes`: refused naming that file (or the
    // probe), or the saved policy.
    let try_load = |f: usize, bytes: &[u8]| -> Result<(), String> {
        std::fs::write(&files[f], bytes).unwrap();
        let loaded = config(&ckpt).and_then(|cfg| load(&ckpt, &cfg, 3, 1, Device::flex()));
        std::fs::write(&files[f], &originals[f]).unwrap();
        let name = files[f].file_name().unwrap().to_string_lossy();
        match loaded {
            Ok(r) if r.agent.policy().act(&state.probe.obs, None) == state.probe.actions => Ok(()),
            Ok(_) => Err(format!("{name}: loaded another policy")),
            Err(e) if e.to_string().contains(&*name) || e.to_string().contains("probe") => Ok(()),
            Err(e) => Err(format!("{name}: {e}")),
        }
    };
    // config.toml cut at each line still parses, with defaults for what is missing (found by
    // CI: the default network sizes, which the weights do not fit).
    let config_toml = files
        .iter()
        .position(|f| f.ends_with("config.toml"))
        .unwrap();
    let text = &originals[config_toml];
    for end in (0..text.len()).filter(|&i| text[i] == b'\n') {
        try_load(config_toml, &text[..end + 1]).unwrap();
    }
    // Each case loads the whole checkpoint: a few dozen cover every file's header and body.
    let mut runner =
        proptest::test_runner::TestRunner::new(proptest::test_runner::Config::with_cases(80));
    let damage = (0..files.len(), any::<usize>(), any::<u8>(), 0..3u8);
    runner
        .run(&damage, |(f, at, byte, how)| {
            let mut bytes = originals[f].clone();
            // Headers come first: half the cases damage the first 200 bytes.
            let i = (if at % 2 == 0 { at % 200 } else { at }) % bytes.len();
            match how {
                0 => bytes[i] = byte,
                1 => bytes.truncate(i),
                _ => bytes.insert(i, byte),
            }
            try_load(f, &bytes).map_err(TestCaseError::fail)
        })
        .unwrap();
}
