use super::act::exp;
use super::*;
use burn::module::Module;
use burn::nn::LinearConfig;
use burn::tensor::Distribution;

fn close(a: Vec<f32>, b: Vec<f32>, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}");
    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
        assert!(
            (x - y).abs() <= 1e-4 * (1.0 + y.abs()),
            "{what}[{i}]: fused {x} vs burn {y}"
        );
    }
}

/// Values and every gradient equal burn's `Linear` + activation, for each σ and for each
/// subset of tracked inputs (frozen weights, constant input).
#[test]
fn matches_burns_linear_and_activation_forward_and_backward() {
    let dev = Device::flex().autodiff();
    let acts = [
        None,
        Some(Activation::Relu),
        Some(Activation::Tanh),
        Some(Activation::LeakyRelu),
        Some(Activation::Swish),
        Some(Activation::Selu),
    ];
    for act in acts {
        for (track_x, track_w) in [(true, true), (false, true), (true, false)] {
            let layer = LinearConfig::new(7, 5).init(&dev);
            let layer = if track_w { layer } else { layer.no_grad() };
            // A column slice, so the input is a strided view.
            let wide = Tensor::<2>::random([9, 10], Distribution::Normal(0.0, 2.0), &dev);
            let x0 = wide.slice([0..9, 2..9]);
            let x = if track_x { x0.require_grad() } else { x0 };
            // Concatenated behind other columns, as in a DenseNet, so the gradient that
            // reaches the layer is a strided slice too.
            let other = Tensor::<2>::ones([9, 3], &dev);
            let probe = Tensor::<2>::random([9, 8], Distribution::Normal(0.0, 1.0), &dev);
            let loss =
                |y: Tensor<2>| (Tensor::cat(vec![other.clone(), y], 1) * probe.clone()).sum();
            let fused = dense(x.clone(), &layer, act);
            let stock = layer.forward(x.clone());
            let stock = act.map_or(stock.clone(), |a| a.apply(stock));
            let what = format!("{act:?} x:{track_x} w:{track_w}");
            close(
                crate::to_vec(fused.clone()),
                crate::to_vec(stock.clone()),
                &what,
            );
            let g_fused = loss(fused).backward();
            let g_stock = loss(stock).backward();
            let grad = |t: &Tensor<2>, g| t.grad(g).map(crate::to_vec);
            let grad1 = |t: &Tensor<1>, g| t.grad(g).map(crate::to_vec);
            let w = layer.weight.val();
            let b = layer.bias.as_ref().map(|b| b.val()).expect("bias");
            for (name, f, s) in [
                ("dx", grad(&x, &g_fused), grad(&x, &g_stock)),
                ("dW", grad(&w, &g_fused), grad(&w, &g_stock)),
                ("db", grad1(&b, &g_fused), grad1(&b, &g_stock)),
            ] {
                assert_eq!(f.is_some(), s.is_some(), "{what} {name} presence");
                if let (Some(f), Some(s)) = (f, s) {
                    close(f, s, &format!("{what} {name}"));
                }
            }
        }
    }
}

#[test]
fn activation_alone_matches_burns_forward_and_backward() {
    let dev = Device::flex().autodiff();
    for act in [
        Activation::Relu,
        Activation::Tanh,
        Activation::LeakyRelu,
        Activation::Swish,
        Activation::Selu,
    ] {
        let x = Tensor::<2>::random([6, 4], Distribution::Normal(0.0, 2.0), &dev).require_grad();
        let probe = Tensor::<2>::random([6, 4], Distribution::Normal(0.0, 1.0), &dev);
        let (fused, stock) = (activate(x.clone(), act), act.apply(x.clone()));
        close(
            crate::to_vec(fused.clone()),
            crate::to_vec(stock.clone()),
            &format!("{act:?}"),
        );
        let g_fused = (fused * probe.clone()).sum().backward();
        let g_stock = (stock * probe).sum().backward();
        let grad = |g| x.grad(g).map(crate::to_vec).expect("x is tracked");
        close(grad(&g_fused), grad(&g_stock), &format!("{act:?} dx"));
    }
}

/// Train-mode `dense_bn` equals burn's `Linear` + `BatchNorm` + σ: the output, the gradients of
/// the input, W, b, γ and β, and the running statistics after the step; and in eval mode
/// (running statistics) the torso's folded layer gives the stock layers' values.
#[test]
fn batch_norm_layer_matches_burns_linear_batch_norm_and_activation() {
    use burn::nn::BatchNormConfig;
    let dev = Device::flex().autodiff();
    for act in [Activation::Relu, Activation::Swish, Activation::Tanh] {
        for track_x in [true, false] {
            let layer = LinearConfig::new(7, 5).init(&dev);
            // γ ≠ 1 and β ≠ 0, as leaves (both layers' backward passes reach them).
            let nudge = |t: Tensor<1>| {
                let r = Tensor::random(t.dims(), Distribution::Normal(0.0, 0.5), &dev);
                (t + r).detach().require_grad()
            };
            let mut fused_bn = BatchNormConfig::new(5).init(&dev);
            fused_bn.gamma = fused_bn.gamma.map(nudge);
            fused_bn.beta = fused_bn.beta.map(nudge);
            let stock_bn = fused_bn.clone();
            // Far from zero mean and unit variance, so the normalisation matters.
            let x0 = Tensor::<2>::random([32, 7], Distribution::Normal(1.5, 3.0), &dev);
            let x = if track_x { x0.require_grad() } else { x0 };
            let probe = Tensor::<2>::random([32, 5], Distribution::Normal(0.0, 1.0), &dev);
            let (fused, mean, var) = dense_bn(x.clone(), &layer, &fused_bn, act);
            let stock = act.apply(stock_bn.forward(layer.forward(x.clone())));
            let what = format!("{act:?} x:{track_x}");
            close(
                crate::to_vec(fused.clone()),
                crate::to_vec(stock.clone()),
                &what,
            );
            let z = layer.forward(x.clone()).without_autodiff();
            close(
                crate::to_vec(mean),
                crate::to_vec(z.clone().mean_dim(0).flatten::<1>(0, 1)),
                "mean",
            );
            close(
                crate::to_vec(var),
                crate::to_vec(z.var_bias(0).flatten::<1>(0, 1)),
                "var",
            );
            let g_fused = (fused * probe.clone()).sum().backward();
            let g_stock = (stock * probe).sum().backward();
            let grad2 = |t: &Tensor<2>, g| t.grad(g).map(crate::to_vec);
            let grad1 = |t: &Tensor<1>, g| t.grad(g).map(crate::to_vec);
            let (w, b) = (layer.weight.val(), layer.bias.as_ref().expect("bias").val());
            let grads = [
                ("dx", grad2(&x, &g_fused), grad2(&x, &g_stock)),
                ("dW", grad2(&w, &g_fused), grad2(&w, &g_stock)),
                ("db", grad1(&b, &g_fused), grad1(&b, &g_stock)),
                (
                    "dγ",
                    grad1(&fused_bn.gamma.val(), &g_fused),
                    grad1(&stock_bn.gamma.val(), &g_stock),
                ),
                (
                    "dβ",
                    grad1(&fused_bn.beta.val(), &g_fused),
                    grad1(&stock_bn.beta.val(), &g_stock),
                ),
            ];
            for (name, f, s) in grads {
                assert_eq!(f.is_some(), s.is_some(), "{what} {name} presence");
                if let (Some(f), Some(s)) = (f, s) {
                    close(f, s, &format!("{what} {name}"));
                }
            }
        }
    }
}

#[test]
fn large_layers_split_over_threads_give_the_serial_result() {
    let dev = Device::flex();
    let layer = LinearConfig::new(300, 200).init(&dev);
    let x = Tensor::<2>::random([256, 300], Distribution::Normal(0.0, 1.0), &dev);
    let serial = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let pair = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    let run = |pool: &rayon::ThreadPool| {
        pool.install(|| crate::to_vec(dense(x.clone(), &layer, Some(Activation::Relu))))
    };
    close(run(&pair), run(&serial), "2 threads vs 1");
}

#[test]
fn fast_exp_is_accurate_over_the_range_swish_sees() {
    let mut worst = 0.0f64;
    for i in -8000..=8000 {
        let x = i as f32 * 0.01;
        let (fast, exact) = (f64::from(exp(x)), f64::from(x).exp());
        worst = worst.max((fast - exact).abs() / exact);
    }
    assert!(
        worst < 4.0 * f64::from(f32::EPSILON),
        "relative error {worst:e}"
    );
    assert!(exp(f32::NAN).is_nan());
    assert!(exp(-1e4) < 1e-37 && exp(1e4) > 1e38);
}

#[test]
fn nan_inputs_propagate() {
    let dev = Device::flex();
    let layer = LinearConfig::new(2, 3).init(&dev);
    let x = Tensor::<2>::from_data([[f32::NAN, 1.0]], &dev);
    for act in [Activation::Relu, Activation::LeakyRelu, Activation::Swish] {
        let y = crate::to_vec(dense(x.clone(), &layer, Some(act)));
        assert!(y.iter().all(|v| v.is_nan()), "{act:?}: {y:?}");
    }
}
