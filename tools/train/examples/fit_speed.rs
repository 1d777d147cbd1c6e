//! Where a policy fit's time goes: batch assembly, forward, backward, optimiser step.
use candle_core::{DType, Device, Tensor};
use candle_nn::{Optimizer, VarBuilder, VarMap};
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    if std::env::var_os("FIT_SPEED_GLIBC_DEFAULTS").is_none() {
        gaitd_train::mlp::retain_freed_memory();
    }
    let (b, w) = (512usize, 2190usize);
    let vars = VarMap::new();
    let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
    let net = gaitd_train::mlp::Mlp::new(vb, &[w, 256, 128, 12])?;
    let mut opt = candle_nn::AdamW::new(vars.all_vars(), Default::default())?;
    let x: Vec<f32> = (0..b * w)
        .map(|i| ((i * 7919) % 1000) as f32 / 1000.0 - 0.5)
        .collect();
    let y: Vec<f32> = (0..b * 12).map(|i| ((i * 31) % 100) as f32 / 100.0).collect();
    let n = 40;
    let (mut ta, mut tf, mut tb, mut ts) = (0.0, 0.0, 0.0, 0.0);
    for _ in 0..n {
        let t0 = Instant::now();
        let xt = Tensor::from_vec(x.clone(), (b, w), &Device::Cpu)?;
        let yt = Tensor::from_vec(y.clone(), (b, 12), &Device::Cpu)?;
        let t1 = Instant::now();
        let l = (net.forward(&xt)? - yt)?.sqr()?.mean_all()?;
        let t2 = Instant::now();
        let g = l.backward()?;
        let t3 = Instant::now();
        opt.step(&g)?;
        let t4 = Instant::now();
        ta += (t1 - t0).as_secs_f64();
        tf += (t2 - t1).as_secs_f64();
        tb += (t3 - t2).as_secs_f64();
        ts += (t4 - t3).as_secs_f64();
    }
    let ms = |t: f64| t / n as f64 * 1e3;
    let flop = 2.0 * b as f64 * (w * 256 + 256 * 128 + 128 * 12) as f64;
    println!(
        "per batch ms: tensors {:.2} forward {:.2} ({:.1} GFLOP/s) backward {:.2} ({:.1} GFLOP/s at 2x) step {:.2}",
        ms(ta),
        ms(tf),
        flop / (tf / n as f64) / 1e9,
        ms(tb),
        2.0 * flop / (tb / n as f64) / 1e9,
        ms(ts)
    );
    Ok(())
}
