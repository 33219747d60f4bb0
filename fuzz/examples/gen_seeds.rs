//! Writes the small committed seeds to `fuzz/seeds/<target>/` (run again when
//! the weight-file format changes; `golden-tests/tests/fuzz_regressions.rs`
//! fails when a committed `load_model` seed stops loading):
//!
//!     cargo run --manifest-path fuzz/Cargo.toml --example gen_seeds
//!
//! `.ci/fuzz` adds the large fixtures (tiny checkpoints, `.pth` test files)
//! to the corpora itself.

use std::path::Path;

use engine_core::format::WeightDtype;
use gaze_detr_fuzz::seeds::{
    checkpoint_state_dict, converted_file, frame_seeds, module_sets, pth_pickle_seed, small_config,
};

fn write(dir: &Path, name: &str, bytes: &[u8]) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    std::fs::write(dir.join(name), bytes)?;
    println!("{} ({} bytes)", dir.join(name).display(), bytes.len());
    Ok(())
}

fn main() -> std::io::Result<()> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("seeds");
    for (i, (name, modules)) in module_sets().into_iter().enumerate() {
        let seed = 1 + i as u64;
        // Converted files: M0..M4 in f32 with shared heads, M4 also in f16
        // with per-layer heads.
        let cfg = small_config(modules, WeightDtype::F32, true);
        let plain = converted_file(&cfg, seed);
        write(&root.join("load_model"), &format!("{name}_f32.safetensors"), &plain)?;
        if name == "m0" || name == "m4" {
            // The same files prepacked, for the `prepacked` target.
            let packed = engine_core::Model::prepack(&plain, true).map_err(std::io::Error::other)?;
            write(&root.join("prepacked"), &format!("{name}_f32.safetensors"), &packed)?;
        }
        if name == "m4" {
            let mut cfg = small_config(modules, WeightDtype::F16, false);
            cfg.u16_window = Some([1000.0, 9000.0]);
            let plain = converted_file(&cfg, seed);
            write(&root.join("load_model"), &format!("{name}_f16_unshared.safetensors"), &plain)?;
            let packed = engine_core::Model::prepack(&plain, true).map_err(std::io::Error::other)?;
            write(&root.join("prepacked"), &format!("{name}_f16_unshared.safetensors"), &packed)?;
        }
        // DINO-shaped state dicts for the converter.
        if name == "m0" || name == "m4" {
            write(
                &root.join("safetensors_convert"),
                &format!("{name}_ckpt.safetensors"),
                &checkpoint_state_dict(&cfg, seed),
            )?;
        }
    }
    let m4 = module_sets()[4].1;
    write(
        &root.join("safetensors_convert"),
        "m4_unshared_ckpt.safetensors",
        &checkpoint_state_dict(&small_config(m4, WeightDtype::F32, false), 9),
    )?;
    for (name, bytes) in frame_seeds() {
        write(&root.join("frames"), name, &bytes)?;
    }
    // The converter's .pth test files, unzipped into `pth_pickle` inputs.
    let pth_dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../converters/tests/data/pth");
    let mut files: Vec<_> = std::fs::read_dir(&pth_dir)?.filter_map(|e| e.ok().map(|e| e.path())).collect();
    files.sort();
    for f in files.iter().filter(|f| f.extension().is_some_and(|e| e == "pth")) {
        let stem = f.file_stem().and_then(|s| s.to_str()).unwrap_or("x");
        match pth_pickle_seed(&std::fs::read(f)?) {
            Some(seed) => write(&root.join("pth_pickle"), &format!("{stem}.pieces"), &seed)?,
            None => println!("{}: not a small stored zip, skipped", f.display()),
        }
    }
    Ok(())
}
