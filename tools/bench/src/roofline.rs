//! Where a plan's time goes: each layer shape the planner runs, timed alone at the batch the
//! planner gives it, split into the activation (ELU against identity), the input packing
//! (the kernel's own routine, timed alone), the padding of the last panel, and the FMA loop;
//! then the whole plan against the sum of its layers.

use std::time::Instant;

use gaitd_mlp::{Activation, Kernel, LayerSpec, Mlp};
use gaitd_weights::obs::{slot, ACTION_DIM, OBS_DIM};

/// One layer the planner runs, and how many rows of it one paper plan pushes through.
#[derive(Debug, Clone, Copy)]
pub struct Shape {
    pub net: &'static str,
    pub layer: &'static str,
    pub inputs: usize,
    pub outputs: usize,
    pub activation: Activation,
    /// Rows per call.
    pub batch: usize,
    /// Rows per paper plan (all calls).
    pub rows_per_plan: usize,
}

/// The paper plan's layers (H 6, N 6, M 500, Mπ 30; rollout chunks of `chunk` rows), and
/// after them the levers measured but not used (`rows_per_plan` 0).
pub fn paper_shapes(chunk: usize) -> Vec<Shape> {
    let (h, n, m, p) = (6, 6, 500, 30);
    let rows = p + n * m;
    let inp = OBS_DIM + ACTION_DIM;
    let step0 = gaitd_planner::STEP0_INPUTS;
    let mut v = Vec::new();
    let mut layer = |net, layer, inputs, outputs, activation, batch, rows_per_plan| {
        v.push(Shape {
            net,
            layer,
            inputs,
            outputs,
            activation,
            batch,
            rows_per_plan,
        })
    };
    use Activation::{Elu, Identity};
    for (net, last) in [("dynamics", slot::PREDICTED_LEN), ("reward", 4)] {
        layer(net, "1, steps 1–5", inp, 256, Elu, chunk, rows * (h - 1));
        layer(net, "1, step 0 (factored)", step0, 256, Elu, chunk, rows);
        layer(net, "2", 256, 128, Elu, chunk, rows * h);
        layer(net, "3", 128, last, Identity, chunk, rows * h);
    }
    layer("value", "1", OBS_DIM, 256, Elu, chunk, rows);
    layer("value", "2", 256, 128, Elu, chunk, rows);
    layer("value", "3", 128, 4, Identity, chunk, rows);
    // The warm start's policy head (its first layer is factored by frame).
    layer("policy head", "2", 256, 128, Elu, p, p * h);
    layer("policy head", "3", 128, ACTION_DIM, Identity, p, p * h);
    // A lever not taken: the dynamics' and the reward's first layers fused into one product.
    layer("dynamics + reward fused (not used)", "1", inp, 512, Elu, chunk, 0);
    v
}

pub struct LayerTiming {
    /// Seconds per call: with its activation, with identity, and the packing alone.
    pub full_s: f64,
    pub identity_s: f64,
    pub pack_s: f64,
    pub padded_outputs: usize,
}

impl LayerTiming {
    pub fn gflops(&self, s: &Shape) -> f64 {
        2.0 * (s.inputs * s.outputs * s.batch) as f64 / self.full_s * 1e-9
    }
}

fn best_time(mut f: impl FnMut(), work_flops: f64) -> f64 {
    let calls = ((0.05e9 / work_flops.max(1.0)) as usize).clamp(3, 200_000);
    let mut best = f64::INFINITY;
    for _ in 0..7 {
        let t = Instant::now();
        for _ in 0..calls {
            f();
        }
        best = best.min(t.elapsed().as_secs_f64() / calls as f64);
    }
    best
}

pub fn time_layer(kernel: Kernel, s: &Shape) -> LayerTiming {
    let w: Vec<f32> = (0..s.inputs * s.outputs)
        .map(|j| ((j * 7) % 13) as f32 * 0.01 - 0.06)
        .collect();
    let b = vec![0.01f32; s.outputs];
    let x: Vec<f32> = (0..s.batch * s.inputs)
        .map(|i| (i % 17) as f32 * 0.1 - 0.8)
        .collect();
    let flops = 2.0 * (s.inputs * s.outputs * s.batch) as f64;
    let run = |act| {
        let spec = [LayerSpec {
            inputs: s.inputs,
            outputs: s.outputs,
            activation: act,
            weight: &w,
            bias: &b,
        }];
        let mlp = Mlp::new(&spec, kernel).expect("kernel available");
        let mut scratch = mlp.scratch(s.batch);
        best_time(
            || {
                let out = mlp
                    .forward(&x, s.inputs, s.batch, &mut scratch)
                    .expect("sizes fit");
                std::hint::black_box(out.data[0]);
            },
            flops,
        )
    };
    let full_s = run(s.activation);
    let identity_s = if s.activation == Activation::Identity {
        full_s
    } else {
        run(Activation::Identity)
    };
    let mut packed = vec![0.0f32; s.batch * s.inputs];
    let pack_s = if gaitd_mlp::probe::pack(kernel, &x, s.inputs, s.batch, s.inputs, &mut packed) {
        best_time(
            || {
                gaitd_mlp::probe::pack(kernel, &x, s.inputs, s.batch, s.inputs, &mut packed);
                std::hint::black_box(packed[0]);
            },
            flops,
        )
    } else {
        0.0
    };
    let nr = match kernel {
        Kernel::Avx512 => 32,
        Kernel::Avx2 => 16,
        Kernel::Glam => 12,
        Kernel::Scalar => 1,
    };
    LayerTiming {
        full_s,
        identity_s,
        pack_s,
        padded_outputs: s.outputs.div_ceil(nr) * nr,
    }
}

/// "32 KiB" of the first cache level that holds `bytes`, from sysfs (data and unified caches).
pub fn cache_level_holding(bytes: usize) -> String {
    let mut levels: Vec<(u32, usize)> = Vec::new();
    for i in 0..8 {
        let dir = format!("/sys/devices/system/cpu/cpu0/cache/index{i}");
        let read = |f: &str| std::fs::read_to_string(format!("{dir}/{f}")).ok();
        let (Some(level), Some(kind), Some(size)) = (read("level"), read("type"), read("size")) else {
            continue;
        };
        if kind.trim() == "Instruction" {
            continue;
        }
        let size = size.trim();
        let kib: usize = size.trim_end_matches('K').parse().unwrap_or(0);
        let kib = if size.ends_with('M') {
            size.trim_end_matches('M').parse::<usize>().unwrap_or(0) * 1024
        } else {
            kib
        };
        if let Ok(l) = level.trim().parse() {
            levels.push((l, kib * 1024));
        }
    }
    levels.sort();
    levels
        .iter()
        .find(|(_, size)| bytes <= *size)
        .map_or("memory".into(), |(l, size)| format!("L{l} ({} KiB)", size / 1024))
}
