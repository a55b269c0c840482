//! The thesis' stacking task (chapter 6) on rapier3d: a grasped block must be brought down onto
//! an irregular tower and released so that it stays there.

use super::{check, noise};
use crate::env::{rng_from, start_reset};
use crate::{Env, EnvError, Outcome, RewardTerm};
use apex_proto::{BoxSpace, RunSpec};
use rand::Rng;
use rand::rngs::StdRng;
use rapier3d::prelude::*;

const DT: f32 = 0.05;
const SOLVER_ITERATIONS: usize = 8;
/// Gripper speed at |action| = 1: linear (m/s) and yaw (rad/s).
const MAX_SPEED: f32 = 0.3;
const MAX_YAW_RATE: f32 = 1.0;
/// The gripper stays in this box around the tower (m).
const WORKSPACE: [f32; 3] = [0.4, 0.4, 1.0];
const RELEASE_ABOVE: f32 = 0.5;
/// A released block has stayed put after this many steps (0.5 s) below both speeds.
const SETTLE_STEPS: usize = 10;
const SETTLE_LINEAR: f32 = 0.01;
const SETTLE_ANGULAR: f32 = 0.05;
/// Below the top face by this much, a released block has fallen off.
const FALLEN: f32 = 0.15;
const SUCCESS_REWARD: f64 = 10.0;
const FAILURE_REWARD: f64 = -5.0;
const PENETRATION_COST: f64 = 1.0;
const PENETRATION_TOLERANCE: f32 = 0.005;
const FRICTION: f32 = 0.8;
const BLOCK_DENSITY: f32 = 500.0;
/// Observation size; the layout is in [`Placement`]'s documentation.
const OBS: usize = 25;

/// `RapierPlacement-v0`: bring a grasped block down onto an irregular tower and release it in a
/// stable pose (the thesis' stacking task, chapter 6).
///
/// - scene (new each reset, from the seed): a fixed tower of three cuboids of random sizes,
///   offsets and yaws, the top one tilted by up to 0.12 rad in roll and pitch, so that its top
///   face — the support — is irregular; a block of random size (half extents 3–5 cm, 500 kg/m³,
///   friction 0.8) held 25 cm above the tower at a random offset and yaw
/// - observation (25): block position minus the target pose (3); block orientation as the first
///   two columns of its rotation matrix (6); block velocity (3); block half extents (3); the top
///   face's normal (3), half extents (2) and x axis (3); released flag (1); settling progress
///   0..1 (1). The target pose is the block resting on the centre of the top face.
/// - action (5): gripper velocity x, y, z (±0.3 m/s) and yaw rate (±1 rad/s) in `[-1, 1]`
///   (clipped); `action[4] > 0.5` releases the block, after which actions no longer matter
/// - reward: while held, `-‖block − target‖` (m) per step, and -1 per step where the block
///   penetrates the tower by more than 5 mm; on termination +10 if the block stayed put on the
///   tower (at rest for 0.5 s, touching the top block and not the ground), -5 if it fell
///   (dropped 15 cm below the top face, or came to rest anywhere else). Terms: `reward_distance`,
///   `reward_penetration`, `reward_outcome`.
/// - terminates when the released block has come to rest or fallen; 200-step time limit
/// - physics: rapier3d, 0.05 s steps with 8 solver iterations, gravity 9.81; the held block is
///   kinematic (it moves as commanded and pushes nothing it cannot), dynamic once released
pub struct Placement {
    spec: RunSpec,
    rng: StdRng,
    world: Option<Scene>,
    terms: [RewardTerm; 3],
}

/// One episode's world and what the task needs to know about it.
struct Scene {
    world: PhysicsWorld,
    block: RigidBodyHandle,
    block_collider: ColliderHandle,
    top_collider: ColliderHandle,
    ground_collider: ColliderHandle,
    half: Vector,
    /// Top face: centre, normal, x axis, half extents.
    face: (Vector, Vector, Vector, [f32; 2]),
    /// The block resting on the face's centre.
    target: Vector,
    yaw: f32,
    released: bool,
    still_for: usize,
}

fn uniform_in(rng: &mut StdRng, lo: f32, hi: f32) -> f32 {
    rng.random_range(lo..hi)
}

impl Placement {
    pub fn new() -> Self {
        Self {
            spec: RunSpec {
                env_id: "RapierPlacement-v0".into(),
                observation_space: BoxSpace {
                    low: vec![f32::NEG_INFINITY; OBS],
                    high: vec![f32::INFINITY; OBS],
                },
                action_space: BoxSpace::uniform(5, -1.0, 1.0),
                max_episode_steps: 200,
                aux_target_dims: None,
            },
            rng: rng_from(None),
            world: None,
            terms: [
                RewardTerm {
                    name: "reward_distance",
                    value: 0.0,
                },
                RewardTerm {
                    name: "reward_penetration",
                    value: 0.0,
                },
                RewardTerm {
                    name: "reward_outcome",
                    value: 0.0,
                },
            ],
        }
    }

    fn build(rng: &mut StdRng) -> Scene {
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::new(0.0, 0.0, -9.81);
        world.integration_parameters.dt = DT;
        world.integration_parameters.num_solver_iterations = SOLVER_ITERATIONS;
        let ground_collider = world.insert_collider(
            ColliderBuilder::cuboid(2.0, 2.0, 0.5)
                .translation(Vector::new(0.0, 0.0, -0.5))
                .friction(FRICTION),
            None,
        );
        // The tower: each level sits on the one below, offset and turned.
        let (mut centre, mut top_z, mut below) = (Vector::ZERO, 0.0f32, [0.14f32, 0.14]);
        let mut top = (ground_collider, Pose::IDENTITY, Vector::ZERO);
        for level in 0..3 {
            let (lo, hi) = if level == 0 {
                (0.10, 0.15)
            } else {
                (0.05, 0.10)
            };
            let half = Vector::new(
                uniform_in(rng, lo, hi),
                uniform_in(rng, lo, hi),
                uniform_in(rng, 0.03, 0.08),
            );
            centre.x += noise::uniform(rng, 0.4 * below[0]);
            centre.y += noise::uniform(rng, 0.4 * below[1]);
            let yaw = noise::uniform(rng, std::f32::consts::PI);
            let (roll, pitch) = if level == 2 {
                (noise::uniform(rng, 0.12), noise::uniform(rng, 0.12))
            } else {
                (0.0, 0.0)
            };
            let rotation = Rotation::from_rotation_z(yaw)
                * Rotation::from_rotation_y(pitch)
                * Rotation::from_rotation_x(roll);
            // A tilted block rests on the corner its tilt lowers most.
            let lift = half.z * roll.cos() * pitch.cos()
                + half.x.max(half.y) * (roll.abs().sin() + pitch.abs().sin());
            let pose = Pose::from_parts(Vector::new(centre.x, centre.y, top_z + lift), rotation);
            let collider = world.insert_collider(
                ColliderBuilder::cuboid(half.x, half.y, half.z)
                    .position(pose)
                    .friction(FRICTION),
                None,
            );
            top_z = pose.translation.z + half.z;
            below = [half.x, half.y];
            top = (collider, pose, half);
        }
        let (top_collider, top_pose, top_half) = top;
        let normal = top_pose.rotation * Vector::Z;
        let face = (
            top_pose.transform_point(Vector::new(0.0, 0.0, top_half.z)),
            normal,
            top_pose.rotation * Vector::X,
            [top_half.x, top_half.y],
        );

        let half = Vector::new(
            uniform_in(rng, 0.03, 0.05),
            uniform_in(rng, 0.03, 0.05),
            uniform_in(rng, 0.03, 0.05),
        );
        let yaw = noise::uniform(rng, std::f32::consts::PI);
        let start = Vector::new(
            face.0.x + noise::uniform(rng, 0.15),
            face.0.y + noise::uniform(rng, 0.15),
            face.0.z + 0.25,
        );
        let block = world.insert_body(
            RigidBodyBuilder::kinematic_position_based()
                .pose(Pose::from_parts(start, Rotation::from_rotation_z(yaw)))
                .can_sleep(false),
        );
        let block_collider = world.insert_collider(
            ColliderBuilder::cuboid(half.x, half.y, half.z)
                .density(BLOCK_DENSITY)
                .friction(FRICTION)
                // Contacts with the fixed tower while held, to measure penetration.
                .active_collision_types(
                    ActiveCollisionTypes::default() | ActiveCollisionTypes::KINEMATIC_FIXED,
                ),
            Some(block),
        );
        Scene {
            world,
            block,
            block_collider,
            top_collider,
            ground_collider,
            target: face.0 + normal * half.z,
            half,
            face,
            yaw,
            released: false,
            still_for: 0,
        }
    }
}

impl Scene {
    fn touching(&self, other: ColliderHandle) -> bool {
        self.world
            .narrow_phase
            .contact_pair(self.block_collider, other)
            .is_some_and(|p| p.has_any_active_contact())
    }

    fn penetration(&self) -> f32 {
        self.world
            .narrow_phase
            .contact_pair(self.block_collider, self.top_collider)
            .and_then(|p| p.find_deepest_contact())
            .map_or(0.0, |(_, c)| (-c.dist).max(0.0))
    }

    fn write_obs(&self, obs: &mut [f32]) {
        let body = &self.world.bodies[self.block];
        let pose = body.position();
        let (x, y) = (pose.rotation * Vector::X, pose.rotation * Vector::Y);
        let (_, normal, axis, half) = self.face;
        let parts: [&[f32]; 9] = [
            &(pose.translation - self.target).to_array(),
            &[x.x, x.y, x.z, y.x, y.y, y.z],
            &body.linvel().to_array(),
            &self.half.to_array(),
            &normal.to_array(),
            &half,
            &axis.to_array(),
            &[f32::from(u8::from(self.released))],
            &[self.still_for as f32 / SETTLE_STEPS as f32],
        ];
        let mut i = 0;
        for part in parts {
            obs[i..i + part.len()].copy_from_slice(part);
            i += part.len();
        }
    }
}

impl Default for Placement {
    fn default() -> Self {
        Self::new()
    }
}

impl Env for Placement {
    fn spec(&self) -> &RunSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) -> Result<(), EnvError> {
        start_reset(&self.spec, &mut self.rng, seed, obs)?;
        let scene = self.world.insert(Self::build(&mut self.rng));
        scene.write_obs(obs);
        Ok(())
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Outcome, EnvError> {
        let s = check(&self.spec, &mut self.world, action, obs)?;
        let a: [f32; 5] = std::array::from_fn(|i| action[i].clamp(-1.0, 1.0));
        if !s.released {
            let body = &mut s.world.bodies[s.block];
            let velocity = Vector::new(a[0], a[1], a[2]) * MAX_SPEED;
            let yaw_rate = a[3] * MAX_YAW_RATE;
            if a[4] > RELEASE_ABOVE {
                body.set_body_type(RigidBodyType::Dynamic, true);
                body.set_linvel(velocity, true);
                body.set_angvel(Vector::new(0.0, 0.0, yaw_rate), true);
                s.released = true;
            } else {
                let w = Vector::from(WORKSPACE);
                let p = (body.translation() + velocity * DT).clamp(-w.with_z(0.0), w);
                s.yaw += yaw_rate * DT;
                body.set_next_kinematic_position(Pose::from_parts(
                    p,
                    Rotation::from_rotation_z(s.yaw),
                ));
            }
        }
        s.world.step();
        let (mut distance, mut penetration, mut outcome, mut terminated) = (0.0, 0.0, 0.0, false);
        let body = &s.world.bodies[s.block];
        if !s.released {
            distance = -f64::from((body.translation() - s.target).length());
            if s.penetration() > PENETRATION_TOLERANCE {
                penetration = -PENETRATION_COST;
            }
        } else {
            let still =
                body.linvel().length() < SETTLE_LINEAR && body.angvel().length() < SETTLE_ANGULAR;
            s.still_for = if still { s.still_for + 1 } else { 0 };
            let fallen = body.translation().z < s.face.0.z - FALLEN;
            if fallen || s.still_for >= SETTLE_STEPS {
                terminated = true;
                let stable =
                    !fallen && s.touching(s.top_collider) && !s.touching(s.ground_collider);
                outcome = if stable {
                    SUCCESS_REWARD
                } else {
                    FAILURE_REWARD
                };
            }
        }
        s.write_obs(obs);
        for (t, v) in self.terms.iter_mut().zip([distance, penetration, outcome]) {
            t.value = v;
        }
        Ok(Outcome {
            reward: distance + penetration + outcome,
            terminated,
            truncated: false,
        })
    }

    fn reward_terms(&self) -> &[RewardTerm] {
        &self.terms
    }
}
