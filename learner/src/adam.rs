//! Adam (Kingma & Ba 2015) with the whole update fused into one pass over each parameter.
//!
//! burn's Adam spends a dozen elementwise tensor ops (each allocating) per parameter per step;
//! on the CPU that was a fifth of an OFENet + SAC update. Here `m`, `v` and `θ` are updated in
//! one loop over each parameter's host buffer. The module is moved through the step, not cloned,
//! so on the CPU that buffer is the parameter's own storage (no copy in or out) unless something
//! else still holds the parameter, e.g. a [`apex_nets::Policy`] snapshot. On a GPU device the read
//! and write are a device round trip per step.
//!
//! State format (a checkpoint's `optim-<name>.safetensors`, an `apex_proto::tensor_file`): for a
//! parameter with id `ID` (decimal, see `apex_nets::stable_ids`), flat F32 tensors `ID.m` and
//! `ID.v`, and metadata `ID.t` (steps taken), `format = "apex-adam"`, `version = "1"`.

use apex_nets::burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use apex_nets::burn::tensor::{Gradients, Tensor};
use apex_nets::{PARALLEL_CHUNK, update_values};
use apex_proto::tensor_file::{self, FileError, Named};
use rayon::prelude::*;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

const FORMAT: &str = "apex-adam";
const VERSION: &str = "1";

/// Hyper-parameters as in PyTorch and the SAC/TD3 reference code. In f64, as PyTorch holds
/// them: each step's coefficients (`1 − β`, the bias corrections) are computed in f64 and
/// rounded to f32 once, so the f32 arithmetic is PyTorch's to the bit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

#[derive(Clone, Debug, Default, PartialEq)]
struct Moments {
    m: Vec<f32>,
    v: Vec<f32>,
    t: i32,
}

#[derive(Clone, Debug, Default)]
pub struct Adam {
    cfg: AdamConfig,
    moments: HashMap<u64, Moments>,
}

struct Step<'a> {
    adam: &'a mut Adam,
    grads: Gradients,
    lr: f64,
}

impl ModuleMapper for Step<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let Some(grad) = param.val().grad_remove(&mut self.grads) else {
            return param;
        };
        let id = param.id.val();
        let grad = grad.into_data();
        let g = grad.as_slice::<f32>().expect("networks compute in f32");
        let Adam { cfg, moments } = &mut *self.adam;
        let s = moments.entry(id).or_insert_with(|| Moments {
            m: vec![0.0; g.len()],
            v: vec![0.0; g.len()],
            t: 0,
        });
        s.t += 1;
        let (b1, b2) = (cfg.beta1, cfg.beta2);
        let k = Coefs {
            b1: b1 as f32,
            one_minus_b1: (1.0 - b1) as f32,
            b2: b2 as f32,
            one_minus_b2: (1.0 - b2) as f32,
            step: (self.lr / (1.0 - b1.powi(s.t))) as f32,
            v_correction: (1.0 - b2.powi(s.t)).sqrt() as f32,
            eps: cfg.eps as f32,
        };
        // Large parameters are split over the learner's threads (the update runs in its pool).
        let n = PARALLEL_CHUNK;
        update_values(param, |p| match g.len() >= 2 * n {
            true => p
                .par_chunks_mut(n)
                .zip(g.par_chunks(n))
                .zip(s.m.par_chunks_mut(n))
                .zip(s.v.par_chunks_mut(n))
                .for_each(|(((p, g), m), v)| k.apply(p, g, m, v)),
            false => k.apply(p, g, &mut s.m, &mut s.v),
        })
    }
}

/// One step's coefficients.
struct Coefs {
    b1: f32,
    one_minus_b1: f32,
    b2: f32,
    one_minus_b2: f32,
    /// `lr / (1 − β₁ᵗ)`.
    step: f32,
    /// `√(1 − β₂ᵗ)`.
    v_correction: f32,
    eps: f32,
}

impl Coefs {
    /// θ ← θ − lr · m̂ / (√v̂ + ε), with m̂ = m / (1 − β₁ᵗ), v̂ = v / (1 − β₂ᵗ).
    fn apply(&self, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
        let Self {
            b1,
            one_minus_b1,
            b2,
            one_minus_b2,
            step,
            v_correction,
            eps,
        } = *self;
        for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m).zip(v) {
            *m = b1 * *m + one_minus_b1 * g;
            *v = b2 * *v + one_minus_b2 * g * g;
            *p -= step * *m / (v.sqrt() / v_correction + eps);
        }
    }
}

impl Adam {
    pub fn new(cfg: AdamConfig) -> Self {
        Self {
            cfg,
            moments: HashMap::new(),
        }
    }

    /// One step on every parameter of `module` that has a gradient in `grads`.
    pub fn step<M: Module>(&mut self, lr: f64, module: &mut M, grads: Gradients) {
        let mut step = Step {
            adam: self,
            grads,
            lr,
        };
        // A panic here is a bug in the step itself (parameters are f32 by construction); it
        // aborts rather than leave `module` moved out.
        replace_with::replace_with_or_abort(module, |m| m.map(&mut step));
    }

    pub fn save(&self, path: &Path) -> Result<(), FileError> {
        let ordered: BTreeMap<_, _> = self.moments.iter().collect();
        let meta: Vec<(String, String)> = ordered
            .iter()
            .map(|(id, s)| (format!("{id}.t"), s.t.to_string()))
            .collect();
        let tensors: Vec<Named<'_>> = ordered
            .iter()
            .flat_map(|(id, s)| {
                [
                    (format!("{id}.m"), vec![s.m.len()], &s.m[..]),
                    (format!("{id}.v"), vec![s.v.len()], &s.v[..]),
                ]
            })
            .collect();
        tensor_file::save(path, FORMAT, VERSION, &meta, &tensors)
    }

    pub fn load(cfg: AdamConfig, path: &Path) -> Result<Self, FileError> {
        let mut f = tensor_file::load(path, FORMAT, VERSION)?;
        let ids: Vec<String> = f
            .meta
            .keys()
            .filter_map(|k| k.strip_suffix(".t").map(str::to_string))
            .collect();
        let mut moments = HashMap::new();
        for id in ids {
            let s = Moments {
                t: f.meta(&format!("{id}.t"))?,
                m: f.take(&format!("{id}.m"))?.1,
                v: f.take(&format!("{id}.v"))?.1,
            };
            let Ok(key) = id.parse::<u64>() else {
                return Err(f.invalid(format!("`{id}` is not a parameter id")));
            };
            if s.m.len() != s.v.len() {
                return Err(f.invalid(format!("moments of parameter {id} differ in length")));
            }
            // A negative second moment is a NaN step (Adam divides by its square root).
            if s.v.iter().any(|&v| v < 0.0) {
                return Err(f.invalid(format!("parameter {id} has a negative second moment")));
            }
            moments.insert(key, s);
        }
        Ok(Self { cfg, moments })
    }
}

struct Sizes(Vec<(u64, usize)>);

impl ModuleVisitor for Sizes {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.push((param.id.val(), param.shape().num_elements()));
    }
}

impl Adam {
    /// Checks that every saved moment belongs to a parameter of `module` with its size; the
    /// fused loop would otherwise silently update a prefix.
    pub fn check<M: Module>(&self, module: &M) -> Result<(), String> {
        let mut sizes = Sizes(Vec::new());
        module.visit(&mut sizes);
        let sizes: HashMap<u64, usize> = sizes.0.into_iter().collect();
        for (id, s) in &self.moments {
            match sizes.get(id) {
                Some(&n) if n == s.m.len() => {}
                Some(&n) => {
                    return Err(format!(
                        "parameter {id} has {n} values, its moments {}",
                        s.m.len()
                    ));
                }
                None => return Err(format!("no parameter {id} in the network")),
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use apex_nets::burn::nn::LinearConfig;
    use apex_nets::burn::tensor::Device;

    /// Three steps of `torch.optim.Adam([w], lr=0.1)` on `f(w) = Σ w²` from `w = [1, -2]`,
    /// as PyTorch 2.15 computes them (`../shared/peers/setup.sh`'s venv):
    ///
    /// ```text
    /// python -c "import torch; w = torch.tensor([1.0, -2.0], requires_grad=True)
    /// opt = torch.optim.Adam([w], lr=0.1)
    /// for _ in range(3): opt.zero_grad(); (w ** 2).sum().backward(); opt.step(); print(w.tolist())"
    /// ```
    #[test]
    fn matches_pytorch() {
        const TORCH: [[f32; 2]; 3] = [
            [0.900_000_04, -1.9],
            [0.800_412_24, -1.800_166_5],
            [0.701_586_3, -1.700_623_4],
        ];
        let dev = Device::flex().autodiff();
        let mut m = W {
            w: Param::from_tensor(Tensor::<1>::from_floats([1.0f32, -2.0], &dev)),
        };
        let mut adam = Adam::new(AdamConfig::default());
        for expected in TORCH {
            let grads = m.w.val().square().sum().backward();
            adam.step(0.1, &mut m, grads);
            let got = apex_nets::to_vec(m.w.val());
            for (g, e) in got.iter().zip(expected) {
                assert_eq!(
                    g.to_bits(),
                    e.to_bits(),
                    "{got:?} vs PyTorch's {expected:?}"
                );
            }
        }
    }

    #[derive(Module, Debug)]
    struct W {
        w: Param<Tensor<1>>,
    }

    #[test]
    fn state_round_trips_and_is_checked_against_the_network() {
        let dev = Device::flex().autodiff();
        let net = apex_nets::stable_ids(LinearConfig::new(3, 2).init(&dev), 100);
        let x = Tensor::<2>::ones([4, 3], &dev);
        let mut adam = Adam::new(AdamConfig::default());
        let grads = net.forward(x.clone()).sum().backward();
        let mut net = net;
        adam.step(1e-3, &mut net, grads);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("adam.safetensors");
        adam.save(&path).unwrap();
        let back = Adam::load(AdamConfig::default(), &path).unwrap();
        assert_eq!(back.moments, adam.moments);
        back.check(&net).unwrap();
        // The next step after a reload is the step without one, bit for bit.
        let mut back = back;
        let (mut a, mut b) = (net.clone(), net.clone());
        let ga = a.forward(x.clone()).sum().backward();
        adam.step(1e-3, &mut a, ga);
        let gb = b.forward(x).sum().backward();
        back.step(1e-3, &mut b, gb);
        let bits = |l: &apex_nets::burn::nn::Linear| {
            let mut v = apex_nets::to_vec(l.weight.val());
            v.extend(apex_nets::to_vec(l.bias.as_ref().unwrap().val()));
            v.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        };
        assert_eq!(bits(&a), bits(&b));
        assert_eq!(back.moments, adam.moments);
        let other = apex_nets::stable_ids(LinearConfig::new(4, 2).init(&dev), 100);
        assert!(back.check(&other).is_err());
        std::fs::write(&path, b"garbage").unwrap();
        assert!(Adam::load(AdamConfig::default(), &path).is_err());
    }
}
