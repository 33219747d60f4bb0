//! Quick GEMM rates (no criterion): the model's main shapes on one thread
//! (or `--threads N`), AVX2 and (where the CPU has it) AVX-512 kernels, best of `--iters`
//! (default 5) runs, next to both FMA peaks measured in the same process.
//! `cargo run --release -p benches --bin gemm-rates [-- --iters N] [--threads N] [--linear] [--attention] [--ffn] [--conv C_IN,C_OUT,SIDE] [--gemm M,N,K] [--pad P]`
//! (`--linear`: the linear shapes, attention (per head and fused) and pool only; `--conv`: that convolution only;
//! `--attention`: the decoder self-attention only (per head and fused); `--ffn`: the encoder FFN blocks only;
//! `--gemm`: that linear shape only, `x W^T + b` with `x` `M x K`, `W` `N x K`;
//! `--pad P`: the linear shapes' input and output row strides P floats longer)
#![allow(clippy::unwrap_used, clippy::expect_used)] // a developer tool: fail loudly

use std::time::Instant;

use benches::rand_vec;
use engine_core::kernels::{
    attention, attention_panels_len, conv3x3_winograd, gemm, max_pool2d_3x3_s2_p1, panels_from_kn, panels_from_nk,
    panels_len, softmax_rows_with, winograd_scratch_lens, AOp, BOp, CpuFeatures, Epilogue, Exec, KernelMode, PackedA,
    PackedB, Parallel, Patches, Path, Scratch, Sequential, Strided, Winograd3x3,
};
use engine_std::threads::host_cpu;

/// Shortest of `iters` timed runs of `run`, in seconds.
fn best_secs(iters: usize, mut run: impl FnMut()) -> f64 {
    (0..iters.max(1))
        .map(|_| {
            let t = Instant::now();
            run();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

/// What every measurement needs.
struct Ctx<'a> {
    iters: usize,
    cpu: CpuFeatures,
    par: &'a dyn Parallel,
    scratch: Scratch<'static>,
    /// (name, kernels, FMA peak of all threads in GFLOP/s).
    modes: Vec<(&'static str, KernelMode, f64)>,
    /// Extra floats on the linear shapes' row strides (`--pad`).
    pad: usize,
}

impl Ctx<'_> {
    /// Best time of `body` run with a fresh `Exec` of `mode`.
    fn time(&mut self, mode: KernelMode, mut body: impl FnMut(&Exec<'_>)) -> f64 {
        let (cpu, par, scratch) = (self.cpu, self.par, &mut self.scratch);
        best_secs(self.iters, || body(&Exec::new(mode, cpu, par, scratch)))
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let arg = |name: &str, default: usize| -> usize {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .and_then(|v| v.parse().ok())
            .unwrap_or(default)
    };
    let (iters, threads) = (arg("--iters", 5), arg("--threads", 1));
    let linear_only = args.iter().any(|a| a == "--linear");
    let list = |name: &str| -> Option<Vec<usize>> {
        let i = args.iter().position(|a| a == name)?;
        Some(args.get(i + 1)?.split(',').filter_map(|x| x.parse().ok()).collect())
    };
    // `--gemm M,N,K`: that linear shape only.
    let gemm_only = list("--gemm");
    // `--conv C_IN,C_OUT,SIDE`: that convolution only.
    let only = list("--conv");
    let pool = engine_std::threads::Pool::new(threads.max(1));
    let par: &dyn Parallel = if threads > 1 { &pool } else { &Sequential };
    let cpu = host_cpu();
    let (p2, p5) = (benches::fma_peak_gflops(), benches::fma512_peak_gflops());
    println!("FMA peak, one thread: AVX2 {p2:.1} GFLOP/s, AVX-512 {p5:.1} GFLOP/s; GEMMs on {threads} thread(s), % of threads x peak");
    let mut modes = vec![("avx2", KernelMode::Avx2, p2 * threads as f64)];
    if Path::select(KernelMode::Auto, cpu) == Path::Avx512 {
        modes.push(("avx512", KernelMode::Auto, p5 * threads as f64));
    }
    let mut cx = Ctx { iters, cpu, par, scratch: Scratch::new(threads.max(1)), modes, pad: arg("--pad", 0) };
    if let Some(&[m, n, k]) = gemm_only.as_deref() {
        linear(&mut cx, &[("linear", m, n, k, 1)]);
        return;
    }
    if args.iter().any(|a| a == "--ffn") {
        ffn_blocks(&mut cx);
        return;
    }
    if args.iter().any(|a| a == "--attention") {
        attention_heads(&mut cx);
        attention_fused(&mut cx);
        return;
    }
    if only.is_none() {
        linear(&mut cx, &LINEAR);
        attention_heads(&mut cx);
        attention_fused(&mut cx);
        ffn_blocks(&mut cx);
        max_pool(&mut cx);
    }
    if !linear_only || only.is_some() {
        convs(&mut cx, only.as_deref());
    }
}

/// Linear layers (`x W^T + b`, W prepacked), the model's shapes, after an
/// in-cache upper bound: a 72 x 256 x 256 product run 200 times, whose
/// operands stay in L2.
const LINEAR: [(&str, usize, usize, usize, usize); 7] = [
    ("in-cache", 72, 256, 256, 200),
    ("linear", 5440, 2048, 256, 1),
    ("linear", 5440, 256, 2048, 1),
    ("linear", 5440, 256, 256, 1),
    ("linear", 900, 256, 256, 1),
    ("linear", 900, 2048, 256, 1),
    ("linear", 900, 256, 2048, 1),
];

/// Rates of `(label, m, n, k, repetitions)` linear products.
fn linear(cx: &mut Ctx<'_>, shapes: &[(&str, usize, usize, usize, usize)]) {
    for &(what, m, n, k, reps) in shapes {
        // Row strides of x and of the output, `--pad P` floats longer.
        let (lda, ldc) = (k + cx.pad, n + cx.pad);
        let a = rand_vec(m * lda, 1);
        let w = PackedB::from_nk(&rand_vec(n * k, 2), n, k).unwrap();
        let bias = rand_vec(n, 3);
        let mut out = vec![0.0f32; m * ldc];
        for (name, mode, peak) in cx.modes.clone() {
            let best = cx.time(mode, |ex| {
                for _ in 0..reps {
                    let (a, b) = (AOp::Rows { a: &a, lda }, BOp::Packed(&w));
                    gemm(ex, m, n, k, a, b, &mut out, ldc, Epilogue::cols(&bias)).unwrap();
                }
            });
            let g = reps as f64 * 2.0 * (m * n * k) as f64 / best / 1e9;
            let padded = if cx.pad > 0 { format!(" pad {}", cx.pad) } else { String::new() };
            println!(
                "{what} {m:>5}x{n:>4}x{k:>4}{padded} {name:>6}: {g:6.1} GFLOP/s ({:3.0}% of its peak)",
                100.0 * g / peak
            );
        }
    }
}

/// The decoder's self-attention per head, q read in place from the q | k
/// rows (stride 2d): scores = q k^T (900 x 900 x 32), then scores v
/// (900 x 32 x 900). As the decoder runs them (k^T and v written into the
/// GEMM's panel layout first, the time includes that) and, against that,
/// with the strided operands that each GEMM task packs again.
fn attention_heads(cx: &mut Ctx<'_>) {
    let (nq, hd, d) = (900, 32, 256);
    let qk = rand_vec(nq * 2 * d, 7);
    let v = rand_vec(nq * d, 8);
    let mut scores = vec![0.0f32; nq * nq];
    let mut attn = vec![0.0f32; nq * d];
    let mut panels = vec![0.0f32; panels_len(hd, nq).unwrap().max(panels_len(nq, hd).unwrap())];
    let gflop = 2.0 * (nq * nq * hd) as f64 / 1e9;
    for (name, mode, peak) in cx.modes.clone() {
        for in_panels in [false, true] {
            let how = if in_panels { "panels" } else { "strided" };
            let best = cx.time(mode, |ex| {
                let b = if in_panels {
                    panels_from_nk(&qk[d..], 2 * d, nq, hd, &mut panels).unwrap();
                    BOp::Panels { b: &panels, stride: 16 * hd }
                } else {
                    BOp::Nk { b: &qk[d..], ldb: 2 * d }
                };
                gemm(ex, nq, nq, hd, AOp::Rows { a: &qk, lda: 2 * d }, b, &mut scores, nq, Epilogue::NONE).unwrap();
            });
            let g = gflop / best;
            println!(
                "attn q k^T {nq}x{nq}x{hd} {how:>7} {name:>6}: {g:6.1} GFLOP/s ({:3.0}% of its peak)",
                100.0 * g / peak
            );
            let best = cx.time(mode, |ex| {
                let b = if in_panels {
                    panels_from_kn(&v, d, nq, hd, &mut panels).unwrap();
                    BOp::Panels { b: &panels, stride: 16 * nq }
                } else {
                    BOp::Kn { b: &v, ldb: d }
                };
                gemm(ex, nq, hd, nq, AOp::Rows { a: &scores, lda: nq }, b, &mut attn, d, Epilogue::NONE).unwrap();
            });
            let g = gflop / best;
            println!(
                "attn p v   {nq}x{hd}x{nq} {how:>7} {name:>6}: {g:6.1} GFLOP/s ({:3.0}% of its peak)",
                100.0 * g / peak
            );
        }
    }
}

/// The encoder's FFN (5440 tokens, 256 -> 2048 -> 256, ReLU between, the
/// residual added) over all tokens at once, as the encoder runs it, and in
/// blocks of 576 or 1152 tokens that reuse one hidden block (4.7 / 9.4 MB)
/// instead of writing the whole 44.6 MB hidden matrix.
fn ffn_blocks(cx: &mut Ctx<'_>) {
    let (s, d, f) = (5440, 256, 2048);
    let x = rand_vec(s * d, 11);
    let w1 = PackedB::from_nk(&rand_vec(f * d, 12), f, d).unwrap();
    let w2 = PackedB::from_nk(&rand_vec(d * f, 13), d, f).unwrap();
    let (b1, b2) = (rand_vec(f, 14), rand_vec(d, 15));
    let mut hidden = vec![0.0f32; s * f];
    let mut y = vec![0.0f32; s * d];
    let gflop = 4.0 * (s * d * f) as f64 / 1e9;
    for (name, mode, peak) in cx.modes.clone() {
        for block in ffn_block_list(s) {
            let best = cx.time(mode, |ex| {
                let mut r0 = 0;
                while r0 < s {
                    let rows = block.min(s - r0);
                    let (xr, yr) = (&x[r0 * d..(r0 + rows) * d], &mut y[r0 * d..(r0 + rows) * d]);
                    let h = &mut hidden[..rows * f];
                    gemm(
                        ex,
                        rows,
                        f,
                        d,
                        AOp::Rows { a: xr, lda: d },
                        BOp::Packed(&w1),
                        h,
                        f,
                        Epilogue::cols(&b1).relu(true),
                    )
                    .unwrap();
                    let epi = Epilogue::cols(&b2).residual(xr, d);
                    gemm(ex, rows, d, f, AOp::Rows { a: h, lda: f }, BOp::Packed(&w2), yr, d, epi).unwrap();
                    r0 += rows;
                }
            });
            let g = gflop / best;
            println!("encoder FFN 5440 tokens, blocks of {block:>4} {name:>6}: {:6.1} ms, {g:6.1} GFLOP/s ({:3.0}% of its peak)", best * 1e3, 100.0 * g / peak);
        }
    }
}

/// The decoder's whole self-attention (8 heads of 32 over 900 queries:
/// both products, the softmax, the panel packing) as the fused kernel runs
/// it, against the same work as the per-head sequence (two GEMMs on
/// panels and a row softmax per head).
fn attention_fused(cx: &mut Ctx<'_>) {
    let (nq, heads, hd) = (900, 8, 32);
    let d = heads * hd;
    let qk = rand_vec(nq * 2 * d, 7);
    let v = rand_vec(nq * d, 8);
    let mut scores = vec![0.0f32; nq * nq];
    let mut out = vec![0.0f32; nq * d];
    let mut panels = vec![0.0f32; attention_panels_len(nq, heads, hd).unwrap()];
    let gflop = heads as f64 * 4.0 * (nq * nq * hd) as f64 / 1e9;
    for (name, mode, peak) in cx.modes.clone() {
        let fused = cx.time(mode, |ex| {
            let (q, k) = (Strided { data: &qk, ld: 2 * d }, Strided { data: &qk[d..], ld: 2 * d });
            attention(ex, nq, heads, hd, q, k, Strided { data: &v, ld: d }, &mut panels, &mut scores, &mut out, d)
                .unwrap();
        });
        let per_head = cx.time(mode, |ex| {
            for h in 0..heads {
                let c0 = h * hd;
                panels_from_nk(&qk[d + c0..], 2 * d, nq, hd, &mut panels).unwrap();
                let b = BOp::Panels { b: &panels, stride: 16 * hd };
                gemm(ex, nq, nq, hd, AOp::Rows { a: &qk[c0..], lda: 2 * d }, b, &mut scores, nq, Epilogue::NONE)
                    .unwrap();
                softmax_rows_with(ex.path(), &mut scores, nq, nq).unwrap();
                panels_from_kn(&v[c0..], d, nq, hd, &mut panels).unwrap();
                let b = BOp::Panels { b: &panels, stride: 16 * nq };
                gemm(ex, nq, hd, nq, AOp::Rows { a: &scores, lda: nq }, b, &mut out[c0..], d, Epilogue::NONE).unwrap();
            }
        });
        for (how, t) in [("per head", per_head), ("fused", fused)] {
            let g = gflop / t;
            println!(
                "attention {nq}x{heads}x{hd} {how:>8} {name:>6}: {:6.2} ms, {g:6.1} GFLOP/s ({:3.0}% of its peak)",
                t * 1e3,
                100.0 * g / peak
            );
        }
    }
}

/// The stem's max pool (64 x 256 x 256 -> 64 x 128 x 128): the reference
/// window loop against the separable planes.
fn max_pool(cx: &mut Ctx<'_>) {
    let x = rand_vec(64 * 256 * 256, 9);
    let mut out = vec![0.0f32; 64 * 128 * 128];
    for (name, mode) in [("reference", KernelMode::Reference), ("fast", KernelMode::Auto)] {
        let best = cx.time(mode, |ex| max_pool2d_3x3_s2_p1(ex, &x, 64, 256, 256, &mut out).unwrap());
        println!("max pool 64x256x256 {name:>9}: {:6.2} ms", best * 1e3);
    }
}

/// Convolutions as GEMM over the implicit patch matrix (`only`: one
/// `[c_in, c_out, side]`), each 3x3 stride-1 one also as Winograd
/// F(2x2, 3x3), rated by the direct convolution's FLOPs.
fn convs(cx: &mut Ctx<'_>, only: Option<&[usize]>) {
    // (c_in, c_out, side, kernel, stride).
    let convs = [
        (256, 256, 64, 3, 1),
        (256, 256, 63, 3, 1),
        (256, 256, 65, 3, 1),
        (256, 256, 32, 3, 1),
        (256, 256, 31, 3, 1),
        (64, 64, 128, 3, 1),
        (64, 64, 127, 3, 1),
        (64, 256, 128, 1, 1),
        (64, 256, 127, 1, 1),
        (256, 64, 128, 1, 1),
        (128, 128, 64, 3, 1),
        (512, 512, 16, 3, 1),
        (2048, 512, 16, 1, 1),
        (512, 2048, 16, 1, 1),
        (1024, 256, 32, 1, 1),
        (3, 64, 512, 7, 2),
    ];
    for (ci, co, side, kk, stride) in convs {
        if only.is_some_and(|o| o != [ci, co, side]) {
            continue;
        }
        let pad = kk / 2;
        let out_side = (side + 2 * pad - kk) / stride + 1;
        let npix = out_side * out_side;
        let x = rand_vec(ci * side * side, 4);
        let w = rand_vec(co * ci * kk * kk, 5);
        let wt = PackedA::from_rows(&w, co, ci * kk * kk).unwrap();
        let mut wino = (kk == 3 && stride == 1).then(|| {
            let (vl, ml) = winograd_scratch_lens(ci, co, side, side, usize::MAX).unwrap();
            (Winograd3x3::from_oihw(&w, co, ci).unwrap(), vec![0.0f32; vl], vec![0.0f32; ml])
        });
        let bias = rand_vec(co, 6);
        let mut out = vec![0.0f32; co * npix];
        let p = Patches {
            input: &x,
            c_in: ci,
            h: side,
            w: side,
            kh: kk,
            kw: kk,
            stride,
            pad,
            h_out: out_side,
            w_out: out_side,
        };
        for (name, mode, peak) in cx.modes.clone() {
            let best = cx.time(mode, |ex| {
                let (a, b) = (AOp::Packed(&wt), BOp::Patches(p));
                gemm(ex, co, npix, ci * kk * kk, a, b, &mut out, npix, Epilogue::rows(&bias)).unwrap();
            });
            let g = 2.0 * (co * ci * kk * kk * npix) as f64 / best / 1e9;
            println!("conv {kk}x{kk}/{stride} {ci:>4}->{co:<4} on {side:>3}^2 {name:>6}: {g:6.1} GFLOP/s ({:3.0}% of its peak)", 100.0 * g / peak);
            if let Some((u, v, m)) = wino.as_mut() {
                let wbest = cx.time(mode, |ex| {
                    conv3x3_winograd(ex, u, &x, side, side, &mut out, Epilogue::rows(&bias), v, m).unwrap();
                });
                println!("  winograd F(2x2,3x3)              {name:>6}: {:6.1} GFLOP/s direct-equivalent, {:.2}x the direct time", g * best / wbest, wbest / best);
            }
        }
    }
}

/// The token blocks `ffn_blocks` times: `GAZE_FFN_BLOCKS=a,b,..` or the default list.
fn ffn_block_list(s: usize) -> Vec<usize> {
    match std::env::var("GAZE_FFN_BLOCKS") {
        Ok(v) => v.split(',').filter_map(|x| x.parse().ok()).collect(),
        Err(_) => vec![576, 1152, s],
    }
}
