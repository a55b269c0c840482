//! A planar runner on rapier2d: HalfCheetah's morphology (gymnasium's `half_cheetah.xml`: the
//! links' lengths, joint anchors, ranges, springs and gears) as rigid capsules and revolute
//! joints, in pure Rust.

use super::{check, noise};
use crate::env::{rng_from, start_reset};
use crate::{Env, EnvError, Outcome, RewardTerm};
use apex_proto::{BoxSpace, RunSpec};
use rand::rngs::StdRng;
use rapier2d::prelude::*;

/// One link of the chain, in MuJoCo's convention (x forward, z up, angles about +y, so a
/// positive angle turns x towards -z); the builder converts to rapier's x-y plane.
struct Link {
    parent: usize,
    /// The joint, in the parent's frame.
    anchor: [f32; 2],
    /// The capsule's centre in the link's frame, its axis angle and half length.
    geom: ([f32; 2], f32, f32),
    range: [f32; 2],
    gear: f32,
    stiffness: f32,
    damping: f32,
}

/// The torso's two capsules: body (fromto -0.5 0 0 → 0.5 0 0) and head.
const TORSO_GEOMS: [([f32; 2], f32, f32); 2] = [
    ([0.0, 0.0], std::f32::consts::FRAC_PI_2, 0.5),
    ([0.6, 0.1], 0.87, 0.15),
];

/// bthigh, bshin, bfoot, fthigh, fshin, ffoot; link 0 is the torso.
const LINKS: [Link; 6] = [
    Link {
        parent: 0,
        anchor: [-0.5, 0.0],
        geom: ([0.1, -0.13], -3.8, 0.145),
        range: [-0.52, 1.05],
        gear: 120.0,
        stiffness: 240.0,
        damping: 6.0,
    },
    Link {
        parent: 1,
        anchor: [0.16, -0.25],
        geom: ([-0.14, -0.07], -2.03, 0.15),
        range: [-0.785, 0.785],
        gear: 90.0,
        stiffness: 180.0,
        damping: 4.5,
    },
    Link {
        parent: 2,
        anchor: [-0.28, -0.14],
        geom: ([0.03, -0.097], -0.27, 0.094),
        range: [-0.4, 0.785],
        gear: 60.0,
        stiffness: 120.0,
        damping: 3.0,
    },
    Link {
        parent: 0,
        anchor: [0.5, 0.0],
        geom: ([-0.07, -0.12], 0.52, 0.133),
        range: [-1.0, 0.7],
        gear: 120.0,
        stiffness: 180.0,
        damping: 4.5,
    },
    Link {
        parent: 4,
        anchor: [-0.14, -0.24],
        geom: ([0.065, -0.09], -0.6, 0.106),
        range: [-1.2, 0.87],
        gear: 60.0,
        stiffness: 120.0,
        damping: 3.0,
    },
    Link {
        parent: 5,
        anchor: [0.13, -0.18],
        geom: ([0.045, -0.07], -0.6, 0.07),
        range: [-0.5, 0.5],
        gear: 30.0,
        stiffness: 60.0,
        damping: 1.5,
    },
];

const RADIUS: f32 = 0.046;
/// MuJoCo's density (1000 kg/m³) over a capsule's cross-section, spread over the 2-D width
/// (2r): each link weighs what it does in HalfCheetah.
const DENSITY_2D: f32 = 1000.0 * std::f32::consts::PI * RADIUS / 2.0;
const FRICTION: f32 = 0.4;
const DT: f32 = 0.05;
const SUBSTEPS: usize = 5;
const START_HEIGHT: f32 = 0.7;
const RESET_NOISE: f32 = 0.1;
const CTRL_COST: f32 = 0.1;

/// MuJoCo's (x, z) and angle about +y to rapier's (x, y) and counter-clockwise angle.
fn angle(mujoco: f32) -> f32 {
    -mujoco
}

fn wrap(a: f32) -> f32 {
    (a + std::f32::consts::PI).rem_euclid(2.0 * std::f32::consts::PI) - std::f32::consts::PI
}

/// `RapierRunner-v0`: HalfCheetah's task on rapier2d — run forward.
///
/// - observation (17, HalfCheetah-v5's layout): torso height and pitch, the 6 joint angles
///   (bthigh, bshin, bfoot, fthigh, fshin, ffoot), torso forward and vertical velocity and
///   pitch rate, the 6 joint velocities; angles in MuJoCo's sign convention
/// - action (6): joint torques in `[-1, 1]` (clipped), times each joint's gear
///   (120, 90, 60, 120, 60, 30 N·m); joints also carry HalfCheetah's springs and dampers
/// - reward: `forward = dx/dt` of the torso, `ctrl = -0.1‖a‖²` of the raw action; never
///   terminates; 1000-step time limit
/// - physics: 0.05 s per step (rapier2d, 5 solver substeps), capsules of HalfCheetah's sizes and
///   masses, friction 0.4, no self-collision, gravity 9.81
/// - reset: torso at 0.7 m, pitch and every joint angle `± U(0.1)`; the body starts as one rigid
///   piece moving with the torso's velocity `0.1·N(0, 1)` (x, z, pitch rate)
pub struct Runner {
    spec: RunSpec,
    rng: StdRng,
    world: Option<PhysicsWorld>,
    /// Torso first, then the links in [`LINKS`] order.
    bodies: Vec<RigidBodyHandle>,
    terms: [RewardTerm; 2],
}

impl Runner {
    pub fn new() -> Self {
        Self {
            spec: RunSpec {
                env_id: "RapierRunner-v0".into(),
                observation_space: BoxSpace {
                    low: vec![f32::NEG_INFINITY; 17],
                    high: vec![f32::INFINITY; 17],
                },
                action_space: BoxSpace::uniform(6, -1.0, 1.0),
                max_episode_steps: 1000,
                aux_target_dims: None,
            },
            rng: rng_from(None),
            world: None,
            bodies: Vec::new(),
            terms: [
                RewardTerm {
                    name: "reward_forward",
                    value: 0.0,
                },
                RewardTerm {
                    name: "reward_ctrl",
                    value: 0.0,
                },
            ],
        }
    }

    /// Builds the world with torso pitch `pitch` and joint angles `q` (MuJoCo convention) and
    /// the torso's velocity `(vx, vz, pitch rate)`.
    fn build(pitch: f32, q: [f32; 6], vel: [f32; 3]) -> (PhysicsWorld, Vec<RigidBodyHandle>) {
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::new(0.0, -9.81);
        world.integration_parameters.dt = DT;
        world.integration_parameters.num_solver_iterations = SUBSTEPS;
        let ground_groups =
            InteractionGroups::new(Group::GROUP_1, Group::ALL, InteractionTestMode::And);
        let body_groups =
            InteractionGroups::new(Group::GROUP_2, Group::GROUP_1, InteractionTestMode::And);
        world.insert_collider(
            ColliderBuilder::cuboid(1000.0, 0.5)
                .translation(Vector::new(0.0, -0.5))
                .friction(FRICTION)
                .collision_groups(ground_groups),
            None,
        );
        let capsule = |(c, a, h): ([f32; 2], f32, f32)| {
            // MuJoCo's capsule axis, z, turned by `a` about +y.
            let dir = Vector::new(a.sin(), a.cos()) * h;
            let c = Vector::new(c[0], c[1]);
            ColliderBuilder::capsule_from_endpoints(c - dir, c + dir, RADIUS)
                .density(DENSITY_2D)
                .friction(FRICTION)
                .collision_groups(body_groups)
        };
        let (omega, v0) = (angle(vel[2]), Vector::new(vel[0], vel[1]));
        let torso_pose = Pose::new(Vector::new(0.0, START_HEIGHT), angle(pitch));
        let rigid = |pose: &Pose| {
            // One rigid piece: every point moves with the torso's linear and angular velocity.
            let r = pose.translation - torso_pose.translation;
            RigidBodyBuilder::dynamic()
                .pose(*pose)
                .linvel(v0 + Vector::new(-r.y, r.x) * omega)
                .angvel(omega)
                .can_sleep(false)
        };
        let torso = world.insert_body(rigid(&torso_pose));
        for g in TORSO_GEOMS {
            world.insert_collider(capsule(g), Some(torso));
        }
        let mut poses = vec![torso_pose];
        let mut bodies = vec![torso];
        for (link, &qi) in LINKS.iter().zip(&q) {
            let anchor = Vector::new(link.anchor[0], link.anchor[1]);
            let pose = poses[link.parent] * Pose::new(anchor, angle(qi));
            let body = world.insert_body(rigid(&pose));
            world.insert_collider(capsule(link.geom), Some(body));
            let [lo, hi] = link.range;
            let joint = RevoluteJointBuilder::new()
                .local_anchor1(anchor)
                .local_anchor2(Vector::ZERO)
                .limits([angle(hi), angle(lo)])
                .motor_model(MotorModel::ForceBased)
                .motor_position(0.0, link.stiffness, link.damping)
                .contacts_enabled(false);
            world.insert_impulse_joint(bodies[link.parent], body, joint);
            poses.push(pose);
            bodies.push(body);
        }
        (world, bodies)
    }
}

fn write_obs(bodies: &[RigidBodyHandle], world: &PhysicsWorld, obs: &mut [f32]) {
    let b = |i: usize| &world.bodies[bodies[i]];
    let torso = b(0);
    obs[0] = torso.translation().y;
    obs[1] = -torso.rotation().angle();
    obs[8] = torso.linvel().x;
    obs[9] = torso.linvel().y;
    obs[10] = -torso.angvel();
    for (i, link) in LINKS.iter().enumerate() {
        let (child, parent) = (b(i + 1), b(link.parent));
        obs[2 + i] = -wrap(child.rotation().angle() - parent.rotation().angle());
        obs[11 + i] = -(child.angvel() - parent.angvel());
    }
}

impl Default for Runner {
    fn default() -> Self {
        Self::new()
    }
}

impl Env for Runner {
    fn spec(&self) -> &RunSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) -> Result<(), EnvError> {
        start_reset(&self.spec, &mut self.rng, seed, obs)?;
        let pitch = noise::uniform(&mut self.rng, RESET_NOISE);
        let q = std::array::from_fn(|_| noise::uniform(&mut self.rng, RESET_NOISE));
        let vel = std::array::from_fn(|_| RESET_NOISE * noise::normal(&mut self.rng));
        let (world, bodies) = Self::build(pitch, q, vel);
        write_obs(&bodies, &world, obs);
        (self.world, self.bodies) = (Some(world), bodies);
        Ok(())
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Outcome, EnvError> {
        let world = check(&self.spec, &mut self.world, action, obs)?;
        let x_before = world.bodies[self.bodies[0]].translation().x;
        for &b in &self.bodies {
            world.bodies[b].reset_torques(false);
        }
        for (i, (link, &a)) in LINKS.iter().zip(action).enumerate() {
            // A joint torque acts on the child and, reversed, on the parent.
            let tau = angle(link.gear * a.clamp(-1.0, 1.0));
            world.bodies[self.bodies[i + 1]].add_torque(tau, true);
            world.bodies[self.bodies[link.parent]].add_torque(-tau, true);
        }
        world.step();
        let forward = f64::from((world.bodies[self.bodies[0]].translation().x - x_before) / DT);
        let ctrl = f64::from(CTRL_COST * action.iter().map(|a| a * a).sum::<f32>());
        write_obs(&self.bodies, world, obs);
        self.terms[0].value = forward;
        self.terms[1].value = -ctrl;
        Ok(Outcome {
            reward: forward - ctrl,
            terminated: false,
            truncated: false,
        })
    }

    fn reward_terms(&self) -> &[RewardTerm] {
        &self.terms
    }
}
