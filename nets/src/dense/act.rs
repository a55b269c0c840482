//! σ of the fused layer and its derivative, with the vectorisable `exp` Swish needs.

use crate::Activation;

/// σ of a fused layer; `Identity` for output heads and for layers followed by BatchNorm.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Act {
    Identity,
    Relu,
    Tanh,
    LeakyRelu,
    Swish,
    Selu,
}

impl From<Activation> for Act {
    fn from(a: Activation) -> Self {
        match a {
            Activation::Relu => Self::Relu,
            Activation::Tanh => Self::Tanh,
            Activation::LeakyRelu => Self::LeakyRelu,
            Activation::Swish => Self::Swish,
            Activation::Selu => Self::Selu,
        }
    }
}

// burn's constants (`activation::leaky_relu(x, 0.01)`, `activation::selu`).
pub(super) const LEAKY_SLOPE: f32 = 0.01;
pub(super) const SELU_ALPHA: f32 = 1.673_263_2;
pub(super) const SELU_SCALE: f32 = 1.050_701;

impl Act {
    /// Swish's derivative needs the pre-activation `z`; every other σ' is a function of `y`.
    pub(super) fn keeps_pre_activation(self) -> bool {
        self == Self::Swish
    }

    pub(super) fn apply(self, z: &mut [f32]) {
        // Branch-free selects so the loops vectorise; `v < 0` (not `max`) lets NaN through, as
        // in PyTorch.
        let each = |z: &mut [f32], f: fn(f32) -> f32| z.iter_mut().for_each(|v| *v = f(*v));
        match self {
            Self::Identity => {}
            Self::Relu => each(z, |v| if v < 0.0 { 0.0 } else { v }),
            Self::Tanh => each(z, f32::tanh),
            Self::LeakyRelu => each(z, |v| if v < 0.0 { v * LEAKY_SLOPE } else { v }),
            Self::Swish => each(z, |v| v / (1.0 + exp(-v))),
            Self::Selu => each(z, |v| match v >= 0.0 {
                true => SELU_SCALE * v,
                false => SELU_SCALE * SELU_ALPHA * v.exp_m1(),
            }),
        }
    }

    /// `dy ← dy ⊙ σ'`, from `kept` = `z` for Swish, `y` otherwise.
    pub(super) fn grad(self, kept: &[f32], dy: &mut [f32]) {
        let each = |dy: &mut [f32], f: fn(f32) -> f32| {
            dy.iter_mut().zip(kept).for_each(|(g, &k)| *g *= f(k));
        };
        match self {
            Self::Identity => {}
            Self::Relu => each(dy, |y| if y > 0.0 { 1.0 } else { 0.0 }),
            Self::Tanh => each(dy, |y| 1.0 - y * y),
            Self::LeakyRelu => each(dy, |y| if y > 0.0 { 1.0 } else { LEAKY_SLOPE }),
            // σ(z) + z σ(z) (1 − σ(z)).
            Self::Swish => each(dy, |z| {
                let s = 1.0 / (1.0 + exp(-z));
                s + z * s * (1.0 - s)
            }),
            // For z < 0, λα eᶻ = y + λα.
            Self::Selu => each(dy, |y| match y > 0.0 {
                true => SELU_SCALE,
                false => y + SELU_SCALE * SELU_ALPHA,
            }),
        }
    }
}

/// `eˣ` to about 2 ulp, branch-free so that the activation loops vectorise (the scalar libm call
/// was a tenth of an update's time in OFENet's Swish layers): `eˣ = 2ᵏ · eʳ` with
/// `k = round(x / ln 2)`, `r = x − k ln 2` split in two parts (Cody–Waite), and `eʳ` by its
/// degree-6 Taylor polynomial on `|r| ≤ ln 2 / 2`. NaN stays NaN; the result saturates at
/// `e^±88`.
pub(super) fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Adding 1.5 · 2²³ rounds to the nearest integer without a rounding instruction (SSE2 has
    // none) and leaves that integer in the low mantissa bits, so `k` needs no float-to-int
    // conversion (whose saturating `as` would not vectorise).
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let shifted = x * LOG2E + ROUND;
    let k = shifted - ROUND;
    let k_bits = shifted.to_bits().wrapping_sub(ROUND.to_bits());
    let r = x - k * LN2_HI - k * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    f32::from_bits(k_bits.wrapping_add(127) << 23) * p
}
