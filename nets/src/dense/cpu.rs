//! The CPU (`Flex`) implementation of the dense ops.

use super::DenseBackend;
use super::act::Act;
use super::matmul::*;
use super::norm;
use burn::backend::Flex;
use burn::backend::flex::FlexTensor;
use burn::tensor::TensorData;

impl DenseBackend for Flex {
    fn dense(x: FlexTensor, w: FlexTensor, b: FlexTensor, act: Act) -> FlexTensor {
        let (x, w, b) = (strided(x), strided(w), packed(b));
        let ([n, i], [wi, o]) = (dims2(&x), dims2(&w));
        assert!(
            wi == i && values(&b).len() == o,
            "dense: input {n}×{i}, weight {wi}×{o}, bias {}",
            values(&b).len()
        );
        let mut y = Vec::with_capacity(n * o);
        for _ in 0..n {
            y.extend_from_slice(values(&b));
        }
        gemm(&mut y, true, Mat::of(&x, false), Mat::of(&w, false));
        act.apply(&mut y);
        from_vec(y, [n, o])
    }

    fn dense_activate(z: FlexTensor, act: Act) -> FlexTensor {
        let z = packed(z);
        let mut y = values(&z).to_vec();
        act.apply(&mut y);
        from_vec(y, dims2(&z))
    }

    fn dense_bn(
        x: FlexTensor,
        w: FlexTensor,
        b: FlexTensor,
        gamma: FlexTensor,
        beta: FlexTensor,
        act: Act,
        epsilon: f64,
    ) -> (FlexTensor, FlexTensor, FlexTensor, FlexTensor) {
        let mut zhat = Self::dense(x, w, b, Act::Identity);
        let shape = dims2(&zhat);
        let (gamma, beta) = (packed(gamma), packed(beta));
        assert!(
            values(&gamma).len() == shape[1] && values(&beta).len() == shape[1],
            "dense_bn: {} features, γ {}, β {}",
            shape[1],
            values(&gamma).len(),
            values(&beta).len()
        );
        let stats = norm::normalize(zhat.storage_mut::<f32>(), shape[1], epsilon);
        let mut y = norm::affine(values(&zhat), values(&gamma), values(&beta));
        let kept = act
            .keeps_pre_activation()
            .then(|| from_vec(y.clone(), shape));
        act.apply(&mut y);
        let y = from_vec(y, shape);
        let stats = [stats.mean, stats.var, stats.inv_std].concat();
        let kept = kept.unwrap_or_else(|| y.clone());
        (y, kept, zhat, from_vec(stats, [3, shape[1]]))
    }

    fn dense_bn_grad(
        kept: FlexTensor,
        zhat: FlexTensor,
        gamma: FlexTensor,
        stats: FlexTensor,
        dy: FlexTensor,
        act: Act,
    ) -> (FlexTensor, FlexTensor, FlexTensor) {
        let mut du = packed(Self::dense_act_grad(kept, dy, act));
        let (zhat, gamma, stats) = (packed(zhat), packed(gamma), packed(stats));
        let o = values(&gamma).len();
        assert_eq!(dims2(&du), dims2(&zhat), "dense_bn: gradient shape");
        let inv_std = &values(&stats)[2 * o..3 * o];
        let [dgamma, dbeta] = norm::backward(
            du.storage_mut::<f32>(),
            values(&zhat),
            values(&gamma),
            inv_std,
        );
        let vector = |v: Vec<f32>| FlexTensor::from_data(TensorData::new(v, [o]));
        (du, vector(dgamma), vector(dbeta))
    }

    fn dense_act_grad(kept: FlexTensor, dy: FlexTensor, act: Act) -> FlexTensor {
        if act == Act::Identity {
            return dy;
        }
        let (kept, mut dy) = (packed(kept), packed(dy));
        assert_eq!(
            kept.layout().shape(),
            dy.layout().shape(),
            "dense: σ' shape"
        );
        act.grad(values(&kept), dy.storage_mut::<f32>());
        dy
    }

    fn dense_grad_weight(x: FlexTensor, d: FlexTensor) -> FlexTensor {
        product(x, true, d, false)
    }

    fn dense_grad_bias(d: FlexTensor) -> FlexTensor {
        let d = packed(d);
        let [_, o] = dims2(&d);
        let mut db = vec![0.0; o];
        for row in values(&d).chunks_exact(o.max(1)) {
            db.iter_mut().zip(row).for_each(|(s, v)| *s += v);
        }
        FlexTensor::from_data(TensorData::new(db, [o]))
    }

    fn dense_grad_input(d: FlexTensor, w: FlexTensor) -> FlexTensor {
        product(d, false, w, true)
    }
}
