//! The student's forward pass for one example, written for its fixed small shapes: weights
//! copied once into flat row-major buffers, scratch space preallocated, one thread, masked
//! positions left out (they receive exactly zero attention and are not pooled, so this equals
//! the masked candle forward). The candle model stays the reference; `tests/student.rs` checks
//! that both agree to 1e-5.

use super::model::ModelConfig;
use super::ModelInput;
use candle_core::Tensor;
use std::collections::HashMap;
use std::sync::Mutex;

struct Lin {
    /// The transpose of candle's `[out, in]` weight, `[in, out]` row-major: rows of outputs to
    /// accumulate.
    wt: Vec<f32>,
    b: Vec<f32>,
    out: usize,
    inp: usize,
}

struct Norm {
    w: Vec<f32>,
    b: Vec<f32>,
}

struct LayerW {
    attn_norm: Norm,
    qkv: Lin,
    out: Lin,
    ffn_norm: Norm,
    up: Lin,
    down: Lin,
}

/// Scratch buffers, reused between calls.
#[derive(Default)]
struct Scratch {
    x: Vec<f32>,
    h: Vec<f32>,
    qkv: Vec<f32>,
    ctx: Vec<f32>,
    tmp: Vec<f32>,
    ffn: Vec<f32>,
    scores: Vec<f32>,
}

/// The fast single-example student.
pub struct FastStudent {
    cfg: ModelConfig,
    tokens: Vec<f32>,
    positions: Vec<f32>,
    types: Vec<f32>,
    timing: Lin,
    acoustic: Lin,
    embed_norm: Norm,
    layers: Vec<LayerW>,
    final_norm: Norm,
    classifier: Lin,
    /// `lexical_head.weight` `[3 * vocab, labels]` when the model has one.
    lexical_head: Option<Vec<f32>>,
    /// Scratch space, reused between calls (a lock, so that one model can serve several threads).
    scratch: Mutex<Scratch>,
}

fn get(t: &HashMap<String, Tensor>, name: &str) -> candle_core::Result<Vec<f32>> {
    let v = t.get(name).ok_or_else(|| candle_core::Error::Msg(format!("no tensor {name}")))?;
    v.flatten_all()?.to_dtype(candle_core::DType::F32)?.to_vec1::<f32>()
}

fn lin(t: &HashMap<String, Tensor>, name: &str, inp: usize, out: usize) -> candle_core::Result<Lin> {
    let w = get(t, &format!("{name}.weight"))?;
    let b = get(t, &format!("{name}.bias"))?;
    if w.len() != inp * out || b.len() != out {
        return Err(candle_core::Error::Msg(format!("{name}: shape does not match the config")));
    }
    let mut wt = vec![0f32; inp * out];
    for o in 0..out {
        for i in 0..inp {
            wt[i * out + o] = w[o * inp + i];
        }
    }
    Ok(Lin { wt, b, out, inp })
}

fn norm(t: &HashMap<String, Tensor>, name: &str) -> candle_core::Result<Norm> {
    Ok(Norm { w: get(t, &format!("{name}.weight"))?, b: get(t, &format!("{name}.bias"))? })
}

/// `y[i, :] = x[i, :] W^T + b` for `rows` rows: each output row starts as the bias and
/// accumulates input value × row of `W^T`, vectorised over the outputs.
#[inline]
fn linear(l: &Lin, x: &[f32], rows: usize, y: &mut Vec<f32>) {
    y.resize(rows * l.out, 0.0);
    for i in 0..rows {
        y[i * l.out..(i + 1) * l.out].copy_from_slice(&l.b);
    }
    #[cfg(target_arch = "x86_64")]
    {
        if avx2() && l.out % 8 == 0 {
            // SAFETY: AVX2 and FMA were detected; the kernel checks the lengths
            unsafe { accumulate_avx2(y, x, &l.wt, rows, l.inp, l.out) };
            return;
        }
    }
    for i in 0..rows {
        let xr = &x[i * l.inp..(i + 1) * l.inp];
        let yr = &mut y[i * l.out..(i + 1) * l.out];
        for (k, &xv) in xr.iter().enumerate() {
            for (yv, wv) in yr.iter_mut().zip(&l.wt[k * l.out..(k + 1) * l.out]) {
                *yv += xv * wv;
            }
        }
    }
}

/// `y[r, :] += sum_k x[r, k] * wt[k, :]` for `rows` rows of `x` (`inp` wide) and `y` (`out` wide,
/// a multiple of 8), four rows at a time so that each loaded piece of `wt` serves four rows.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn accumulate_avx2(y: &mut [f32], x: &[f32], wt: &[f32], rows: usize, inp: usize, out: usize) {
    use std::arch::x86_64::*;
    assert!(y.len() >= rows * out && x.len() >= rows * inp && wt.len() >= inp * out && out % 8 == 0);
    let (py, px, pw) = (y.as_mut_ptr(), x.as_ptr(), wt.as_ptr());
    let mut r = 0;
    // SAFETY: all offsets stay below the lengths asserted above
    while r < rows {
        let block = (rows - r).min(4);
        let mut j = 0;
        while j < out {
            let mut acc = [_mm256_setzero_ps(); 4];
            for (b, a) in acc.iter_mut().enumerate().take(block) {
                *a = _mm256_loadu_ps(py.add((r + b) * out + j));
            }
            for k in 0..inp {
                let w = _mm256_loadu_ps(pw.add(k * out + j));
                for (b, a) in acc.iter_mut().enumerate().take(block) {
                    *a = _mm256_fmadd_ps(_mm256_set1_ps(*px.add((r + b) * inp + k)), w, *a);
                }
            }
            for (b, a) in acc.iter().enumerate().take(block) {
                _mm256_storeu_ps(py.add((r + b) * out + j), *a);
            }
            j += 8;
        }
        r += block;
    }
}

#[inline]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    {
        if avx2() {
            // SAFETY: AVX2 and FMA were detected on this CPU
            return unsafe { dot_avx2(a, b) };
        }
    }
    dot_plain(a, b)
}

/// erf on f32 without a branch or a library call, so that a loop of it vectorises:
/// `x P(x^2) / Q(x^2)` on `x` clamped to [-4, 4] (erf is 1 to f32 precision beyond), with P and Q
/// fitted for this crate (Sanathanan-Koerner least squares on [0, 4]). Largest error against
/// `libm::erff` on a grid of 2e6 points in [-6, 6]: 4.3e-7; of the GELU built on it: 1e-6.
#[inline(always)]
fn erf_fast(x: f32) -> f32 {
    const P: [f32; 7] =
        [1.128_378_9, 0.208_914_76, 0.051_757_89, 0.004_077_120_7, 0.000_150_242_69, -1.969_929_8e-6, 1.933_584e-8];
    const Q: [f32; 5] = [1.0, 0.518_475_06, 0.118_710_75, 0.015_116_021, 0.001_045_276_5];
    let x = x.clamp(-4.0, 4.0);
    let z = x * x;
    let p = ((((((P[6] * z + P[5]) * z + P[4]) * z + P[3]) * z + P[2]) * z + P[1]) * z + P[0]) * x;
    let q = (((Q[4] * z + Q[3]) * z + Q[2]) * z + Q[1]) * z + Q[0];
    p / q
}

/// exp on f32 for `x <= 0` (softmax after subtracting the maximum) without a branch or a library
/// call: `2^n e^r` with `n = floor(x log2 e + 1/2)`, `r = x - n ln 2` in [-ln 2 / 2, ln 2 / 2],
/// e^r by its Taylor series to the 6th power (relative error under 2e-7); inputs below -87 give
/// about 1.6e-38 instead of a denormal or 0.
#[inline(always)]
fn exp_neg(x: f32) -> f32 {
    let x = x.clamp(-87.0, 0.0);
    let n = (x * std::f32::consts::LOG2_E + 0.5).floor();
    // ln 2 in two parts, so that n ln 2 is subtracted without rounding error
    let r = x - n * 0.693_145_75 - n * 1.428_606_8e-6;
    let e = 1.0 + r * (1.0 + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    f32::from_bits(((n as i32 + 127) as u32) << 23) * e
}

/// `v = GELU(v)` (the erf form) for every value.
fn gelu_slice(v: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if avx2() {
            // SAFETY: AVX2 and FMA were detected on this CPU
            return unsafe { gelu_avx2(v) };
        }
    }
    gelu_plain(v)
}

#[inline(always)]
fn gelu_plain(v: &mut [f32]) {
    for x in v.iter_mut() {
        *x = (erf_fast(*x * std::f32::consts::FRAC_1_SQRT_2) + 1.0) * 0.5 * *x;
    }
}

/// The same loop, compiled for AVX2 (LLVM vectorises it eight wide).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn gelu_avx2(v: &mut [f32]) {
    gelu_plain(v)
}

/// `v = exp(v)` for values at most 0, and their sum.
fn exp_neg_slice(v: &mut [f32]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    {
        if avx2() {
            // SAFETY: AVX2 and FMA were detected on this CPU
            return unsafe { exp_neg_avx2(v) };
        }
    }
    exp_neg_plain(v)
}

#[inline(always)]
fn exp_neg_plain(v: &mut [f32]) -> f32 {
    let mut sum = 0.0;
    for x in v.iter_mut() {
        *x = exp_neg(*x);
        sum += *x;
    }
    sum
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn exp_neg_avx2(v: &mut [f32]) -> f32 {
    exp_neg_plain(v)
}

#[cfg(target_arch = "x86_64")]
fn avx2() -> bool {
    use std::sync::OnceLock;
    static HAS: OnceLock<bool> = OnceLock::new();
    *HAS.get_or_init(|| std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma"))
}

#[inline]
fn dot_plain(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0f32; 8];
    let mut ca = a.chunks_exact(8);
    let mut cb = b.chunks_exact(8);
    for (x, y) in (&mut ca).zip(&mut cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    let mut s: f32 = acc.iter().sum();
    for (x, y) in ca.remainder().iter().zip(cb.remainder()) {
        s += x * y;
    }
    s
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dot_avx2(a: &[f32], b: &[f32]) -> f32 {
    use std::arch::x86_64::*;
    let n = a.len().min(b.len());
    let (pa, pb) = (a.as_ptr(), b.as_ptr());
    let mut acc0 = _mm256_setzero_ps();
    let mut acc1 = _mm256_setzero_ps();
    let mut i = 0;
    // SAFETY: every load reads 8 floats at i..i+8 <= n of both slices
    while i + 16 <= n {
        acc0 = _mm256_fmadd_ps(_mm256_loadu_ps(pa.add(i)), _mm256_loadu_ps(pb.add(i)), acc0);
        acc1 = _mm256_fmadd_ps(_mm256_loadu_ps(pa.add(i + 8)), _mm256_loadu_ps(pb.add(i + 8)), acc1);
        i += 16;
    }
    while i + 8 <= n {
        acc0 = _mm256_fmadd_ps(_mm256_loadu_ps(pa.add(i)), _mm256_loadu_ps(pb.add(i)), acc0);
        i += 8;
    }
    let acc = _mm256_add_ps(acc0, acc1);
    let mut lanes = [0f32; 8];
    _mm256_storeu_ps(lanes.as_mut_ptr(), acc);
    let mut s = lanes.iter().sum::<f32>();
    while i < n {
        s += *pa.add(i) * *pb.add(i);
        i += 1;
    }
    s
}

fn layer_norm(n: &Norm, x: &[f32], rows: usize, d: usize, eps: f32, y: &mut Vec<f32>) {
    y.resize(rows * d, 0.0);
    for i in 0..rows {
        let xr = &x[i * d..(i + 1) * d];
        let mean = xr.iter().sum::<f32>() / d as f32;
        let var = xr.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d as f32;
        let inv = 1.0 / (var + eps).sqrt();
        for k in 0..d {
            y[i * d + k] = (xr[k] - mean) * inv * n.w[k] + n.b[k];
        }
    }
}

impl FastStudent {
    /// Copies the weights of a checkpoint (the tensors of `model.safetensors`).
    pub fn new(t: &HashMap<String, Tensor>, cfg: &ModelConfig) -> candle_core::Result<FastStudent> {
        let d = cfg.hidden;
        let layers = (0..cfg.layers)
            .map(|i| {
                let p = format!("layers.{i}");
                Ok(LayerW {
                    attn_norm: norm(t, &format!("{p}.attn_norm"))?,
                    qkv: lin(t, &format!("{p}.attn.qkv"), d, 3 * d)?,
                    out: lin(t, &format!("{p}.attn.out"), d, d)?,
                    ffn_norm: norm(t, &format!("{p}.ffn_norm"))?,
                    up: lin(t, &format!("{p}.ffn.up"), d, cfg.ffn)?,
                    down: lin(t, &format!("{p}.ffn.down"), cfg.ffn, d)?,
                })
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(FastStudent {
            tokens: get(t, "embeddings.tokens.weight")?,
            positions: get(t, "embeddings.positions.weight")?,
            types: get(t, "embeddings.types.weight")?,
            timing: lin(t, "embeddings.timing", cfg.timing_dim, d)?,
            acoustic: lin(t, "embeddings.acoustic", cfg.acoustic_dim, d)?,
            embed_norm: norm(t, "embeddings.norm")?,
            layers,
            final_norm: norm(t, "final_norm")?,
            classifier: lin(t, "classifier", d, cfg.labels)?,
            lexical_head: if cfg.lexical_head { Some(get(t, "lexical_head.weight")?) } else { None },
            cfg: cfg.clone(),
            scratch: Mutex::new(Scratch::default()),
        })
    }

    /// Logits (before temperature) of one example.
    pub fn logits(&self, input: &ModelInput) -> [f32; 4] {
        let cfg = &self.cfg;
        let d = cfg.hidden;
        let eps = cfg.layer_norm_eps as f32;
        let mut sc = self.scratch.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        let Scratch { x, h, qkv, ctx, tmp, ffn, scores } = &mut *sc;
        let l = input.ids.len().min(cfg.max_tokens);
        let n_ac = if input.acoustic.is_some() { cfg.acoustic_tokens } else { 0 };
        let s = l + 1 + n_ac;
        x.clear();
        x.resize(s * d, 0.0);
        for i in 0..l {
            let id = (input.ids[i] as usize).min(cfg.vocab_size - 1);
            let t = input.type_ids[i] as usize;
            for k in 0..d {
                x[i * d + k] = self.tokens[id * d + k] + self.positions[i * d + k] + self.types[t * d + k];
            }
        }
        linear(&self.timing, &input.timing, 1, tmp);
        for k in 0..d {
            x[l * d + k] = tmp[k] + self.types[3 * d + k];
        }
        if let Some(a) = &input.acoustic {
            for (j, tok) in a.iter().enumerate() {
                linear(&self.acoustic, tok, 1, tmp);
                let row = l + 1 + j;
                for k in 0..d {
                    x[row * d + k] = tmp[k] + self.types[(4 + j) * d + k];
                }
            }
        }
        std::mem::swap(x, h);
        layer_norm(&self.embed_norm, h, s, d, eps, x);
        let heads = cfg.heads;
        let hd = d / heads;
        let scale = 1.0 / (hd as f32).sqrt();
        for layer in &self.layers {
            layer_norm(&layer.attn_norm, x, s, d, eps, h);
            linear(&layer.qkv, h, s, qkv);
            ctx.clear();
            ctx.resize(s * d, 0.0);
            scores.resize(s, 0.0);
            for head in 0..heads {
                let qo = head * hd;
                let ko = d + head * hd;
                let vo = 2 * d + head * hd;
                for i in 0..s {
                    let q = &qkv[i * 3 * d + qo..i * 3 * d + qo + hd];
                    let mut max = f32::NEG_INFINITY;
                    for j in 0..s {
                        let v = dot(q, &qkv[j * 3 * d + ko..j * 3 * d + ko + hd]) * scale;
                        scores[j] = v;
                        max = max.max(v);
                    }
                    scores[..s].iter_mut().for_each(|v| *v -= max);
                    let sum = exp_neg_slice(&mut scores[..s]);
                    let c = &mut ctx[i * d + qo..i * d + qo + hd];
                    for j in 0..s {
                        let p = scores[j] / sum;
                        let v = &qkv[j * 3 * d + vo..j * 3 * d + vo + hd];
                        for k in 0..hd {
                            c[k] += p * v[k];
                        }
                    }
                }
            }
            linear(&layer.out, ctx, s, tmp);
            for (xv, t) in x.iter_mut().zip(tmp.iter()) {
                *xv += t;
            }
            layer_norm(&layer.ffn_norm, x, s, d, eps, h);
            linear(&layer.up, h, s, ffn);
            gelu_slice(ffn);
            linear(&layer.down, ffn, s, tmp);
            for (xv, t) in x.iter_mut().zip(tmp.iter()) {
                *xv += t;
            }
        }
        layer_norm(&self.final_norm, x, s, d, eps, h);
        let mut pooled = vec![0f32; d];
        for i in 0..s {
            for k in 0..d {
                pooled[k] += h[i * d + k];
            }
        }
        pooled.iter_mut().for_each(|v| *v /= s as f32);
        linear(&self.classifier, &pooled, 1, tmp);
        let mut out = [tmp[0], tmp[1], tmp[2], tmp[3]];
        if let Some(head) = &self.lexical_head {
            let labels = cfg.labels;
            for i in 0..l {
                let id = (input.ids[i] as usize).min(cfg.vocab_size - 1);
                let row = (input.type_ids[i] as usize).min(2) * cfg.vocab_size + id;
                for (k, o) in out.iter_mut().enumerate() {
                    *o += head[row * labels + k];
                }
            }
        }
        out
    }

    /// Calibrated probabilities of one example.
    pub fn probs(&self, input: &ModelInput, temperature: f64) -> [f32; 4] {
        super::softmax_t(self.logits(input), temperature)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_erf_and_exp_match_libm() {
        let (mut erf_worst, mut exp_worst) = (0f32, 0f32);
        for i in 0..=200_000 {
            let x = -6.0 + 12.0 * i as f32 / 200_000.0;
            erf_worst = erf_worst.max((erf_fast(x) - libm::erff(x)).abs());
            let y = -30.0 * i as f32 / 200_000.0;
            exp_worst = exp_worst.max((exp_neg(y) - libm::expf(y)).abs() / libm::expf(y));
        }
        assert!(erf_worst < 6e-7, "erf differs by {erf_worst}");
        assert!(exp_worst < 5e-7, "exp differs by {exp_worst} (relative)");
        assert_eq!(exp_neg(0.0), 1.0);
        assert!(exp_neg(-200.0) > 0.0 && exp_neg(-200.0) < 1e-37);
        // the slices, with the AVX2 path where the CPU has it, give the scalar values
        let mut v: Vec<f32> = (0..1000).map(|i| (i as f32 * 0.37).sin() * 5.0).collect();
        let want: Vec<f32> =
            v.iter().map(|&x| (libm::erff(x * std::f32::consts::FRAC_1_SQRT_2) + 1.0) * 0.5 * x).collect();
        gelu_slice(&mut v);
        let worst = v.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
        assert!(worst < 3e-6, "GELU differs by {worst}");
        let mut e: Vec<f32> = (0..53).map(|i| -(i as f32) * 0.4).collect();
        let sum = exp_neg_slice(&mut e);
        let want: f32 = (0..53).map(|i| libm::expf(-(i as f32) * 0.4)).sum();
        assert!((sum - want).abs() / want < 1e-6 && (e[10] - libm::expf(-4.0)).abs() < 1e-8);
    }
}
