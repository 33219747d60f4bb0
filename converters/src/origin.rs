//! Where each tensor of the engine's file comes from in a PyTorch (DINO)
//! state dict: converter-only knowledge, kept out of the no_std core. The
//! engine's table (`engine_core::format::tensor_specs`) names every tensor
//! once; this module maps an engine name to its checkpoint origin by the
//! naming rules of the format (see `engine_core::format`):
//!
//! * backbone convolutions (`backbone.0.body.*`) carry their frozen
//!   BatchNorm folded in: `X.weight` from `X.weight` and the BN's
//!   parameters, `X.bias` from the BN alone (`convK` pairs with `bnK`,
//!   `downsample.0` with `downsample.1`);
//! * the decoder's heads (`bbox_embed.{i}.*`, `class_embed.{i}.*`) have
//!   the alias names DINO registers them under (spec section 1), which must
//!   hold identical copies;
//! * everything else is copied under its own name.

use engine_core::format::{names, ModelConfig, TensorSpec};

/// Checkpoint keys that feed training only; the converter drops them.
pub const TRAINING_ONLY_PREFIXES: &[&str] = &["label_enc."];

/// FrozenBatchNorm2d epsilon (DINO), used when folding.
pub const BN_EPS: f64 = 1e-5;

/// Where a converted tensor comes from in a PyTorch (DINO) state dict.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Origin {
    /// The tensor under this name, unchanged (aliases listed after it must be
    /// identical copies).
    Copy { name: String, aliases: Vec<String> },
    /// `conv.weight * bn.weight / sqrt(bn.running_var + 1e-5)` per output channel.
    FoldedConvWeight { conv: String, bn: String },
    /// `bn.bias - bn.running_mean * bn.weight / sqrt(bn.running_var + 1e-5)`.
    FoldedConvBias { bn: String },
}

/// The origin of `spec` in a checkpoint of configuration `cfg`.
pub fn origin(spec: &TensorSpec, cfg: &ModelConfig) -> Origin {
    let name = spec.name.as_str();
    if let Some(rest) = name.strip_prefix(names::BODY).and_then(|r| r.strip_prefix('.')) {
        if let Some((conv, wb)) = rest.rsplit_once('.') {
            let bn = bn_of(conv);
            let (conv, bn) = (format!("{}.{conv}", names::BODY), format!("{}.{bn}", names::BODY));
            return match wb {
                "weight" => Origin::FoldedConvWeight { conv, bn },
                _ => Origin::FoldedConvBias { bn },
            };
        }
    }
    let n = cfg.dec_layers;
    // Layer i's heads: one module shared by all layers (DINO's default)
    // or one per layer; each registered as `X.{k}` and
    // `transformer.decoder.X.{k}` for every layer k using it.
    let users = |i: usize| -> Vec<usize> {
        if cfg.shared_heads {
            (0..n).collect()
        } else {
            vec![i]
        }
    };
    let aliases = |head: &str, i: usize, tail: &str| -> Vec<String> {
        let mut v = Vec::new();
        for k in users(i) {
            if k != i {
                v.push(format!("{head}.{k}.{tail}"));
            }
            v.push(format!("transformer.decoder.{head}.{k}.{tail}"));
        }
        v
    };
    for head in ["bbox_embed", "class_embed"] {
        let Some(rest) = name.strip_prefix(head).and_then(|r| r.strip_prefix('.')) else { continue };
        if let Some((i, tail)) = rest.split_once('.') {
            if let Ok(i) = i.parse::<usize>() {
                return Origin::Copy { name: name.to_string(), aliases: aliases(head, i, tail) };
            }
        }
    }
    Origin::Copy { name: name.to_string(), aliases: vec![] }
}

/// The BatchNorm that follows a ResNet convolution (`layer1.0.conv2` ->
/// `layer1.0.bn2`, `downsample.0` -> `downsample.1`, the stem's `conv1` ->
/// `bn1`).
fn bn_of(conv: &str) -> String {
    if let Some(p) = conv.strip_suffix("downsample.0") {
        return format!("{p}downsample.1");
    }
    match conv.rsplit_once('.') {
        Some((p, last)) => format!("{p}.{}", last.replacen("conv", "bn", 1)),
        None => conv.replacen("conv", "bn", 1),
    }
}

#[cfg(test)]
#[allow(clippy::panic)] // a failed match is the test's failure
mod tests {
    use super::*;
    use engine_core::format::Modules;

    fn spec(name: &str) -> TensorSpec {
        TensorSpec {
            name: engine_core::error::name(name),
            shape: engine_core::error::dims(&[1]),
            role: engine_core::format::Role::Values,
        }
    }

    #[test]
    fn backbone_convolutions_fold_their_batchnorm() {
        let cfg = ModelConfig::paper(Modules::default());
        let o = |n: &str| origin(&spec(n), &cfg);
        assert_eq!(
            o("backbone.0.body.conv1.weight"),
            Origin::FoldedConvWeight { conv: "backbone.0.body.conv1".into(), bn: "backbone.0.body.bn1".into() }
        );
        assert_eq!(
            o("backbone.0.body.layer3.5.conv2.bias"),
            Origin::FoldedConvBias { bn: "backbone.0.body.layer3.5.bn2".into() }
        );
        assert_eq!(
            o("backbone.0.body.layer1.0.downsample.0.weight"),
            Origin::FoldedConvWeight {
                conv: "backbone.0.body.layer1.0.downsample.0".into(),
                bn: "backbone.0.body.layer1.0.downsample.1".into()
            }
        );
    }

    #[test]
    fn shared_heads_list_every_alias_dino_registers() {
        let mut cfg = ModelConfig::paper(Modules::default());
        cfg.dec_layers = 3;
        let Origin::Copy { aliases, .. } = origin(&spec("bbox_embed.0.layers.2.bias"), &cfg) else {
            panic!("not a copy")
        };
        let want = [
            "transformer.decoder.bbox_embed.0.layers.2.bias",
            "bbox_embed.1.layers.2.bias",
            "transformer.decoder.bbox_embed.1.layers.2.bias",
            "bbox_embed.2.layers.2.bias",
            "transformer.decoder.bbox_embed.2.layers.2.bias",
        ];
        assert_eq!(aliases, want);
        cfg.shared_heads = false;
        let Origin::Copy { aliases, .. } = origin(&spec("class_embed.2.weight"), &cfg) else { panic!("not a copy") };
        assert_eq!(aliases, ["transformer.decoder.class_embed.2.weight"]);
        assert_eq!(
            origin(&spec("transformer.level_embed"), &cfg),
            Origin::Copy { name: "transformer.level_embed".into(), aliases: vec![] }
        );
    }
}
