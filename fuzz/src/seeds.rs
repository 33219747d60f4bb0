//! Small valid inputs, built from `engine_core::format` (so they follow the
//! format as it is): converted weight files for `load_model`, DINO-shaped
//! state dicts (unfolded BatchNorm, head aliases, a training-only tensor)
//! for `safetensors_convert`, and frame headers for `frames`.

use std::collections::HashMap;

use converters::origin::Origin;
use engine_core::format::{self, ModelConfig, Modules, PaqiConfig, WeightDtype, FORMAT_NAME, META_CONFIG, META_FORMAT};
use safetensors::tensor::{Dtype, TensorView};

/// A small configuration (d_model 8, one block per stage, 64x64 input).
pub fn small_config(modules: Modules, dtype: WeightDtype, shared_heads: bool) -> ModelConfig {
    ModelConfig {
        d_model: 8,
        nheads: 4,
        enc_layers: 1,
        dec_layers: 2,
        dim_feedforward: 16,
        num_levels: 4,
        enc_points: 1,
        dec_points: 2,
        num_queries: 12,
        num_classes: 2,
        backbone_width: 1,
        backbone_blocks: [1, 1, 1, 1],
        input_size: [64, 64],
        num_select: 10,
        priority_grid: [16, 16],
        paqi: PaqiConfig { k: 2, r: 2, ..PaqiConfig::default() },
        gn_groups: 8,
        shared_heads,
        dtype,
        ..ModelConfig::paper(modules)
    }
}

/// Deterministic small values (xorshift), in [-scale, scale].
struct Values(u64);

impl Values {
    fn next(&mut self, scale: f32) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        let unit = (self.0 >> 40) as f32 / (1u64 << 24) as f32; // [0, 1)
        (unit * 2.0 - 1.0) * scale
    }
}

fn encode(values: &[f32], dtype: WeightDtype) -> (Dtype, Vec<u8>) {
    match dtype {
        WeightDtype::F32 => (Dtype::F32, values.iter().flat_map(|v| v.to_le_bytes()).collect()),
        WeightDtype::F16 => (Dtype::F16, values.iter().flat_map(|&v| half_bits(v).to_le_bytes()).collect()),
    }
}

/// f32 -> IEEE half bits (round to nearest; inputs are small and normal).
fn half_bits(v: f32) -> u16 {
    converters::f64_to_f16_bits(f64::from(v)).unwrap_or(0)
}

fn serialize(tensors: &[(String, Dtype, Vec<usize>, Vec<u8>)], metadata: Option<HashMap<String, String>>) -> Vec<u8> {
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .filter_map(|(n, d, s, b)| TensorView::new(*d, s.clone(), b).ok().map(|v| (n.clone(), v)))
        .collect();
    safetensors::serialize(views, metadata).unwrap_or_default()
}

/// A converted weight file for `cfg` (random small weights).
pub fn converted_file(cfg: &ModelConfig, seed: u64) -> Vec<u8> {
    let mut rng = Values(seed | 1);
    let tensors: Vec<_> = format::tensor_specs(cfg)
        .into_iter()
        .map(|s| {
            let v: Vec<f32> = (0..s.numel()).map(|_| rng.next(0.2)).collect();
            let (d, b) = encode(&v, cfg.dtype);
            (s.name.to_string(), d, s.shape.to_vec(), b)
        })
        .collect();
    let md = HashMap::from([
        (META_FORMAT.to_owned(), FORMAT_NAME.to_owned()),
        (META_CONFIG.to_owned(), format::config_json(cfg)),
    ]);
    serialize(&tensors, Some(md))
}

/// A DINO-shaped f32 state dict (what PyTorch would save) for `cfg`:
/// convolutions with their frozen BatchNorm, every alias of the decoder
/// heads, and a training-only `label_enc.weight`.
pub fn checkpoint_state_dict(cfg: &ModelConfig, seed: u64) -> Vec<u8> {
    let mut rng = Values(seed | 1);
    let mut out: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    let mut put = |name: String, shape: Vec<usize>, v: Vec<f32>| {
        let (d, b) = encode(&v, WeightDtype::F32);
        out.push((name, d, shape, b));
    };
    for spec in format::tensor_specs(cfg) {
        let n = spec.numel();
        match converters::origin::origin(&spec, cfg) {
            Origin::Copy { name, aliases } => {
                let v: Vec<f32> = (0..n).map(|_| rng.next(0.2)).collect();
                for a in aliases {
                    put(a, spec.shape.to_vec(), v.clone());
                }
                put(name, spec.shape.to_vec(), v);
            }
            Origin::FoldedConvWeight { conv, bn } => {
                let c = spec.shape.first().copied().unwrap_or(0);
                put(format!("{conv}.weight"), spec.shape.to_vec(), (0..n).map(|_| rng.next(0.2)).collect());
                put(format!("{bn}.weight"), vec![c], (0..c).map(|_| 1.0 + rng.next(0.1)).collect());
                put(format!("{bn}.bias"), vec![c], (0..c).map(|_| rng.next(0.1)).collect());
                put(format!("{bn}.running_mean"), vec![c], (0..c).map(|_| rng.next(0.1)).collect());
                put(format!("{bn}.running_var"), vec![c], (0..c).map(|_| 1.0 + rng.next(0.5)).collect());
            }
            Origin::FoldedConvBias { .. } => {}
        }
    }
    put(
        "label_enc.weight".into(),
        vec![cfg.num_classes + 1, cfg.d_model],
        vec![0.0; (cfg.num_classes + 1) * cfg.d_model],
    );
    serialize(&out, None)
}

/// Every module set of the paper (M0..M4).
pub fn module_sets() -> [(&'static str, Modules); 5] {
    let m = |priority_head, rpfm, paqi| Modules { priority_head, rpfm, paqi };
    [
        ("m0", m(false, false, false)),
        ("m1", m(true, false, false)),
        ("m2", m(true, true, false)),
        ("m3", m(true, false, true)),
        ("m4", m(true, true, true)),
    ]
}

/// `(name, bytes)` seeds of the `frames` target (layout in
/// [`crate::harness::frame`]).
pub fn frame_seeds() -> Vec<(&'static str, Vec<u8>)> {
    let head = |flags: u8, w: u16, h: u16| -> Vec<u8> {
        let mut v = vec![flags];
        v.extend_from_slice(&w.to_le_bytes());
        v.extend_from_slice(&h.to_le_bytes());
        v
    };
    let ramp: Vec<u8> = (0..=255u8).collect();
    let mut out = Vec::new();
    let mut gray8 = head(0, 40, 30);
    gray8.extend_from_slice(&ramp);
    out.push(("gray8_m0", gray8));
    let mut rgb = head(1 | 4, 33, 17);
    rgb.extend_from_slice(&ramp);
    out.push(("rgb8_m4", rgb));
    let mut g16 = head(2 | 4, 64, 48);
    g16.extend(ramp.iter().flat_map(|&v| (u16::from(v) * 200).to_le_bytes()));
    out.push(("gray16_m4", g16));
    let mut exact = head(8, 4, 3);
    exact.extend_from_slice(&[1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12]);
    out.push(("exact_gray8", exact));
    out.push(("tall_gray16", head(2, 1, 1024)));
    out.push(("huge", head(16 | 0xe0, 4000, 3)));
    out.push(("empty", head(0, 0, 5)));
    out
}

fn le16(b: &[u8], at: usize) -> Option<usize> {
    Some(usize::from(u16::from_le_bytes(b.get(at..at + 2)?.try_into().ok()?)))
}

fn le32(b: &[u8], at: usize) -> Option<usize> {
    usize::try_from(u32::from_le_bytes(b.get(at..at + 4)?.try_into().ok()?)).ok()
}

/// The entries of a small (non-ZIP64) stored zip, from its central directory.
pub fn zip_entries(zip: &[u8]) -> Option<Vec<(String, &[u8])>> {
    let eocd = zip.windows(4).rposition(|w| w == b"PK\x05\x06")?;
    let (count, mut at) = (le16(zip, eocd + 10)?, le32(zip, eocd + 16)?);
    let mut out = Vec::new();
    for _ in 0..count {
        let (size, nl, el, cl, local) =
            (le32(zip, at + 20)?, le16(zip, at + 28)?, le16(zip, at + 30)?, le16(zip, at + 32)?, le32(zip, at + 42)?);
        let name = String::from_utf8(zip.get(at + 46..at + 46 + nl)?.to_vec()).ok()?;
        let start = local + 30 + le16(zip, local + 26)? + le16(zip, local + 28)?;
        out.push((name, zip.get(start..start + size)?));
        at += 46 + nl + el + cl;
    }
    Some(out)
}

/// A `.pth` as a `pth_pickle` input: its storages and `data.pkl`.
pub fn pth_pickle_seed(pth: &[u8]) -> Option<Vec<u8>> {
    let entries = zip_entries(pth)?;
    let pickle = entries.iter().find(|(n, _)| n.ends_with("/data.pkl"))?.1;
    let storages: Vec<(&[u8], &[u8])> = entries
        .iter()
        .filter_map(|(n, d)| n.split_once("/data/").map(|(_, k)| (k.as_bytes(), *d)))
        .filter(|(k, _)| !k.contains(&b'/'))
        .collect();
    Some(crate::harness::pack_pth_pieces(&storages, pickle))
}
