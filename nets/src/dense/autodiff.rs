//! The differentiable dense ops: each records one backward step that runs only the GEMMs
//! its tracked inputs need.

use super::DenseBackend;
use super::act::Act;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, AutodiffBackend, Backend};

#[derive(Debug)]
struct DenseStep;

impl<B: DenseBackend> Backward<B, 3> for DenseStep {
    /// `x`, `W`, what σ' needs, σ.
    type State = (FloatTensor<B>, FloatTensor<B>, FloatTensor<B>, Act);

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let (x, w, kept, act) = ops.state;
        let [node_x, node_w, node_b] = ops.parents;
        let d = B::dense_act_grad(kept, grads.consume::<B>(&ops.node), act);
        if let Some(node) = node_w {
            grads.register::<B>(node.id, B::dense_grad_weight(x, d.clone()));
        }
        if let Some(node) = node_b {
            grads.register::<B>(node.id, B::dense_grad_bias(d.clone()));
        }
        if let Some(node) = node_x {
            grads.register::<B>(node.id, B::dense_grad_input(d, w));
        }
    }
}

#[derive(Debug)]
struct DenseBnStep;

impl<B: DenseBackend> Backward<B, 5> for DenseBnStep {
    /// `x`, `W`, what σ' needs, `ẑ`, `γ`, the batch statistics, σ.
    type State = (
        FloatTensor<B>,
        FloatTensor<B>,
        FloatTensor<B>,
        FloatTensor<B>,
        FloatTensor<B>,
        FloatTensor<B>,
        Act,
    );

    fn backward(self, ops: Ops<Self::State, 5>, grads: &mut Gradients, _: &mut Checkpointer) {
        let (x, w, kept, zhat, gamma, stats, act) = ops.state;
        let [node_x, node_w, node_b, node_gamma, node_beta] = ops.parents;
        let dy = grads.consume::<B>(&ops.node);
        let (dz, dgamma, dbeta) = B::dense_bn_grad(kept, zhat, gamma, stats, dy, act);
        if let Some(node) = node_gamma {
            grads.register::<B>(node.id, dgamma);
        }
        if let Some(node) = node_beta {
            grads.register::<B>(node.id, dbeta);
        }
        if let Some(node) = node_w {
            grads.register::<B>(node.id, B::dense_grad_weight(x, dz.clone()));
        }
        if let Some(node) = node_b {
            grads.register::<B>(node.id, B::dense_grad_bias(dz.clone()));
        }
        if let Some(node) = node_x {
            grads.register::<B>(node.id, B::dense_grad_input(dz, w));
        }
    }
}

#[derive(Debug)]
struct ActStep;

impl<B: DenseBackend> Backward<B, 1> for ActStep {
    /// What σ' needs, σ.
    type State = (FloatTensor<B>, Act);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let (kept, act) = ops.state;
        let [node] = ops.parents;
        let dy = grads.consume::<B>(&ops.node);
        if let Some(node) = node {
            grads.register::<B>(node.id, B::dense_act_grad(kept, dy, act));
        }
    }
}

/// Differentiable [`DenseBackend::dense`], [`DenseBackend::dense_activate`] and
/// [`DenseBackend::dense_bn`] (its `y`); the helpers are not differentiated again (their
/// outputs are untracked).
impl<B: DenseBackend, C: CheckpointStrategy> DenseBackend for Autodiff<B, C> {
    fn dense(
        x: FloatTensor<Self>,
        w: FloatTensor<Self>,
        b: FloatTensor<Self>,
        act: Act,
    ) -> FloatTensor<Self> {
        let prep = DenseStep
            .prepare::<C>([x.node(), w.node(), b.node()])
            .compute_bound()
            .stateful();
        let (x, w, b) = (x.into_primitive(), w.into_primitive(), b.into_primitive());
        match prep {
            OpsKind::Tracked(prep) => {
                let (y, kept) = match act.keeps_pre_activation() {
                    true => {
                        let z = B::dense(x.clone(), w.clone(), b, Act::Identity);
                        (B::dense_activate(z.clone(), act), z)
                    }
                    false => {
                        let y = B::dense(x.clone(), w.clone(), b, act);
                        (y.clone(), y)
                    }
                };
                prep.finish((x, w, kept, act), y)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::dense(x, w, b, act)),
        }
    }

    fn dense_activate(z: FloatTensor<Self>, act: Act) -> FloatTensor<Self> {
        let prep = ActStep.prepare::<C>([z.node()]).compute_bound().stateful();
        let z = z.into_primitive();
        match prep {
            OpsKind::Tracked(prep) => {
                let y = B::dense_activate(z.clone(), act);
                let kept = if act.keeps_pre_activation() {
                    z
                } else {
                    y.clone()
                };
                prep.finish((kept, act), y)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::dense_activate(z, act)),
        }
    }

    fn dense_bn(
        x: FloatTensor<Self>,
        w: FloatTensor<Self>,
        b: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        act: Act,
        epsilon: f64,
    ) -> (
        FloatTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
        FloatTensor<Self>,
    ) {
        let parents = [x.node(), w.node(), b.node(), gamma.node(), beta.node()];
        let prep = DenseBnStep.prepare::<C>(parents).compute_bound().stateful();
        let (x, w, b) = (x.into_primitive(), w.into_primitive(), b.into_primitive());
        let (gamma, beta) = (gamma.into_primitive(), beta.into_primitive());
        let (y, kept, zhat, stats) =
            B::dense_bn(x.clone(), w.clone(), b, gamma.clone(), beta, act, epsilon);
        let y = match prep {
            OpsKind::Tracked(prep) => prep.finish(
                (x, w, kept.clone(), zhat.clone(), gamma, stats.clone(), act),
                y,
            ),
            OpsKind::UnTracked(prep) => prep.finish(y),
        };
        (
            y,
            untracked::<B, C>(kept),
            untracked::<B, C>(zhat),
            untracked::<B, C>(stats),
        )
    }

    fn dense_bn_grad(
        kept: FloatTensor<Self>,
        zhat: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        stats: FloatTensor<Self>,
        dy: FloatTensor<Self>,
        act: Act,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let (dz, dgamma, dbeta) = B::dense_bn_grad(
            kept.into_primitive(),
            zhat.into_primitive(),
            gamma.into_primitive(),
            stats.into_primitive(),
            dy.into_primitive(),
            act,
        );
        (
            untracked::<B, C>(dz),
            untracked::<B, C>(dgamma),
            untracked::<B, C>(dbeta),
        )
    }

    fn dense_act_grad(
        kept: FloatTensor<Self>,
        dy: FloatTensor<Self>,
        act: Act,
    ) -> FloatTensor<Self> {
        untracked::<B, C>(B::dense_act_grad(
            kept.into_primitive(),
            dy.into_primitive(),
            act,
        ))
    }

    fn dense_grad_weight(x: FloatTensor<Self>, d: FloatTensor<Self>) -> FloatTensor<Self> {
        untracked::<B, C>(B::dense_grad_weight(x.into_primitive(), d.into_primitive()))
    }

    fn dense_grad_bias(d: FloatTensor<Self>) -> FloatTensor<Self> {
        untracked::<B, C>(B::dense_grad_bias(d.into_primitive()))
    }

    fn dense_grad_input(d: FloatTensor<Self>, w: FloatTensor<Self>) -> FloatTensor<Self> {
        untracked::<B, C>(B::dense_grad_input(d.into_primitive(), w.into_primitive()))
    }
}

fn untracked<B: Backend, C: CheckpointStrategy>(t: FloatTensor<B>) -> FloatTensor<Autodiff<B, C>> {
    <Autodiff<B, C> as AutodiffBackend>::from_inner(t)
}
