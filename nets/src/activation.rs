use burn::tensor::{Tensor, activation};
use serde::{Deserialize, Serialize};

/// The activations the thesis' architecture search compares (§2.4.1).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    #[default]
    Relu,
    Tanh,
    LeakyRelu,
    /// `x · sigmoid(x)`, a.k.a. SiLU; the paper's choice for OFENet.
    Swish,
    Selu,
}

impl Activation {
    pub fn apply<const D: usize>(self, x: Tensor<D>) -> Tensor<D> {
        match self {
            Self::Relu => activation::relu(x),
            Self::Tanh => activation::tanh(x),
            Self::LeakyRelu => activation::leaky_relu(x, 0.01),
            Self::Swish => activation::silu(x),
            Self::Selu => activation::selu(x),
        }
    }
}
