//! `gaze-detr-convert`: a thin command line over the `converters` library.
//! Arguments are parsed with std only (a dozen `--flag value` options do not
//! justify a dependency).

use std::io::{BufWriter, Write as _};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use converters::source::read_pth;
use converters::{
    convert_state_dict_to, inspect, read_source, sha256_hex, ConvertError, ConvertOptions, InputKind, KeyMap,
    SourceSelect,
};
use engine_core::format::WeightDtype;

/// Write to stdout; once a write fails (the reader of a pipe has gone:
/// `| head`, `| true`) the rest of the output is dropped quietly instead of
/// panicking as `println!` does, and the run finishes as it would have.
fn stdout(args: std::fmt::Arguments<'_>) {
    use std::io::Write;
    use std::sync::atomic::{AtomicBool, Ordering};
    static GONE: AtomicBool = AtomicBool::new(false);
    if GONE.load(Ordering::Relaxed) {
        return;
    }
    let mut o = std::io::stdout().lock();
    if o.write_fmt(args).and_then(|()| o.flush()).is_err() {
        GONE.store(true, Ordering::Relaxed);
    }
}

/// Write a line to stderr, ignoring a closed stderr.
fn stderr(args: std::fmt::Arguments<'_>) {
    use std::io::Write;
    let _ = writeln!(std::io::stderr().lock(), "{args}");
}

macro_rules! say {
    ($($t:tt)*) => { stdout(format_args!($($t)*)) };
}
macro_rules! sayln {
    ($($t:tt)*) => { stdout(format_args!("{}\n", format_args!($($t)*))) };
}
macro_rules! complain {
    ($($t:tt)*) => { stderr(format_args!($($t)*)) };
}

const USAGE: &str = "\
usage:
  gaze-detr-convert convert IN OUT [options]
  gaze-detr-convert inspect FILE [--nheads N] [--select S] [--key-map FILE]
  gaze-detr-convert prepack CONVERTED OUT [--no-winograd]

IN is a PyTorch checkpoint (.pth: the zip format of torch.save, stored or
re-zipped with deflate) or a .safetensors state dict, wrappers' key prefixes
(module., _orig_mod., model.) stripped; OUT is the engine's weight file (safetensors with gaze_detr metadata).
`inspect` accepts a .pth, a .safetensors state dict or a converted file.

options (defaults from the inference contract):
  --dtype f32|f16            weight dtype of OUT (f32)
  --layout plain|packed      tensor layout of OUT (plain): packed writes the
                             kernels' panels (BN folded, Winograd filters,
                             64-byte aligned), read in place by the engine
  --no-winograd              with --layout packed: no Winograd filters
  --input-size HxW           model input, e.g. 512x512 (512x512)
  --num-select N             detections kept by post-processing (300)
  --select model|ema|KEY     which dict of a .pth holds the state dict (auto:
                             top level, else `model`, else `state_dict`;
                             ema: `ema_model`, `model_ema` or `ema`; a/b: path)
  --nheads N                 attention heads, not derivable from shapes (8)
  --gn-groups N              GroupNorm groups (32)
  --paqi-radius N            PAQI suppression radius (2)
  --paqi-gate on|off         PAQI gate (on)
  --gate-max X               gate: minimum max(P) (0.005)
  --gate-entropy X           gate: maximum normalized entropy (0.85)
  --gate-ratio X             gate: minimum top1/top2 (1.05)
  --priority-grid HxW        priority grid (64x64)
  --mean a,b,c --std a,b,c   input normalization (ImageNet)
  --u16-window lo,hi         16-bit frames: map [lo, hi] to [0, 1] (v/65535)
  --key-map FILE             rename source keys: `from -> to` or `from=to` per
                             line (# comments; longest prefix wins) or JSON
  --allow-unknown            ignore unknown source tensors (warn) instead of failing
";

/// A usage error (exit code 2).
struct Usage(String);

impl From<String> for Usage {
    fn from(s: String) -> Self {
        Usage(s)
    }
}

enum Failure {
    Usage(Usage),
    Convert(ConvertError),
    Io(String),
}

impl From<Usage> for Failure {
    fn from(u: Usage) -> Self {
        Failure::Usage(u)
    }
}

impl From<ConvertError> for Failure {
    fn from(e: ConvertError) -> Self {
        Failure::Convert(e)
    }
}

fn parse_num<T: std::str::FromStr>(flag: &str, v: &str) -> Result<T, Usage> {
    v.trim().parse().map_err(|_| Usage(format!("{flag}: `{v}` is not a valid number")))
}

fn parse_list<T: std::str::FromStr + Copy, const N: usize>(flag: &str, v: &str, sep: char) -> Result<[T; N], Usage> {
    let parts: Vec<&str> = v.split(sep).collect();
    if parts.len() != N {
        return Err(Usage(format!("{flag}: expected {N} values separated by `{sep}`, found `{v}`")));
    }
    let mut out = Vec::with_capacity(N);
    for p in parts {
        out.push(parse_num::<T>(flag, p)?);
    }
    <[T; N]>::try_from(out).map_err(|_| Usage(format!("{flag}: expected {N} values")))
}

/// `HxW`, or one number for a square.
fn parse_size(flag: &str, v: &str) -> Result<[usize; 2], Usage> {
    if v.contains(['x', 'X']) {
        parse_list::<usize, 2>(flag, &v.replace('X', "x"), 'x')
    } else {
        let n = parse_num(flag, v)?;
        Ok([n, n])
    }
}

struct Parsed {
    positional: Vec<String>,
    opts: ConvertOptions,
}

fn parse_args(args: &[String]) -> Result<Parsed, Usage> {
    let mut opts = ConvertOptions::default();
    let mut positional = Vec::new();
    let mut mean_std = (false, false);
    let mut no_winograd = false;
    let mut i = 0;
    while i < args.len() {
        let arg = &args[i];
        i += 1;
        let Some(flag_body) = arg.strip_prefix("--") else {
            positional.push(arg.clone());
            continue;
        };
        let (flag, inline) = match flag_body.split_once('=') {
            Some((f, v)) => (format!("--{f}"), Some(v.to_owned())),
            None => (arg.clone(), None),
        };
        if flag == "--allow-unknown" {
            opts.allow_unknown = true;
            continue;
        }
        if flag == "--no-winograd" {
            no_winograd = true;
            continue;
        }
        let value = match inline {
            Some(v) => v,
            None => {
                let v = args.get(i).cloned().ok_or_else(|| Usage(format!("{flag} needs a value")))?;
                i += 1;
                v
            }
        };
        let v = value.as_str();
        match flag.as_str() {
            "--dtype" => {
                opts.dtype = match v {
                    "f32" | "F32" | "float32" => WeightDtype::F32,
                    "f16" | "F16" | "float16" => WeightDtype::F16,
                    _ => return Err(Usage(format!("--dtype: `{v}` is not f32 or f16"))),
                }
            }
            "--layout" => {
                opts.layout = match v {
                    "plain" => converters::WeightLayout::Plain,
                    "packed" => converters::WeightLayout::Packed { winograd: true },
                    _ => return Err(Usage(format!("--layout: `{v}` is not plain or packed"))),
                }
            }
            "--input-size" => opts.input_size = parse_size(&flag, v)?,
            "--num-select" => opts.num_select = parse_num(&flag, v)?,
            "--select" => opts.select = SourceSelect::parse(v),
            "--nheads" => opts.nheads = Some(parse_num(&flag, v)?),
            "--gn-groups" => opts.gn_groups = parse_num(&flag, v)?,
            "--paqi-radius" => opts.paqi_radius = parse_num(&flag, v)?,
            "--paqi-gate" => {
                opts.paqi_gate = match v {
                    "on" | "true" | "1" => true,
                    "off" | "false" | "0" => false,
                    _ => return Err(Usage(format!("--paqi-gate: `{v}` is not on or off"))),
                }
            }
            "--gate-max" => opts.gate_max = parse_num(&flag, v)?,
            "--gate-entropy" => opts.gate_entropy = parse_num(&flag, v)?,
            "--gate-ratio" => opts.gate_ratio = parse_num(&flag, v)?,
            "--priority-grid" => opts.priority_grid = parse_size(&flag, v)?,
            "--mean" => {
                opts.mean = parse_list::<f32, 3>(&flag, v, ',')?;
                mean_std.0 = true;
            }
            "--std" => {
                opts.std = parse_list::<f32, 3>(&flag, v, ',')?;
                mean_std.1 = true;
            }
            "--u16-window" => opts.u16_window = Some(parse_list::<f32, 2>(&flag, v, ',')?),
            "--key-map" => {
                let text = std::fs::read_to_string(v).map_err(|e| Usage(format!("--key-map {v}: {e}")))?;
                opts.key_map = KeyMap::parse(&text).map_err(|e| Usage(format!("--key-map {v}: {e}")))?;
            }
            _ => return Err(Usage(format!("unknown option {flag}"))),
        }
    }
    if mean_std.0 != mean_std.1 {
        return Err(Usage("--mean and --std go together".into()));
    }
    if no_winograd {
        match opts.layout {
            converters::WeightLayout::Packed { .. } => {
                opts.layout = converters::WeightLayout::Packed { winograd: false }
            }
            converters::WeightLayout::Plain => return Err(Usage("--no-winograd goes with --layout packed".into())),
        }
    }
    Ok(Parsed { positional, opts })
}

fn read_file(path: &Path) -> Result<Vec<u8>, Failure> {
    std::fs::read(path).map_err(|e| Failure::Io(format!("{}: {e}", path.display())))
}

fn kind_of(bytes: &[u8], path: &Path) -> Result<InputKind, Failure> {
    if let Some(k) = InputKind::detect(bytes) {
        return Ok(k);
    }
    match path.extension().and_then(|e| e.to_str()) {
        Some("pth" | "pt" | "ckpt" | "bin") => Ok(InputKind::Pth),
        Some("safetensors") => Ok(InputKind::Safetensors),
        _ => Err(ConvertError::UnknownInput.into()),
    }
}

fn run_convert(input: &Path, output: &Path, mut opts: ConvertOptions) -> Result<(), Failure> {
    let t0 = Instant::now();
    let bytes = read_file(input)?;
    let kind = kind_of(&bytes, input)?;
    opts.source_name = input.file_name().map(|n| n.to_string_lossy().into_owned());
    let sha = sha256_hex(&bytes);
    // Written next to OUT and renamed when complete, so OUT is never a
    // partial file.
    let mut tmp = output.as_os_str().to_owned();
    tmp.push(".partial");
    let tmp = PathBuf::from(tmp);
    let result = (|| -> Result<_, Failure> {
        let file = std::fs::File::create(&tmp).map_err(|e| Failure::Io(format!("{}: {e}", tmp.display())))?;
        let mut sink = BufWriter::with_capacity(1 << 20, file);
        if let converters::WeightLayout::Packed { .. } = opts.layout {
            // Prepacking runs the engine's loaders over the whole plain
            // file: built in memory, then written at once.
            let sd = read_source(&bytes, kind, &opts)?;
            let c = converters::convert_state_dict(sd, sha, &opts)?;
            sink.write_all(&c.bytes)
                .and_then(|()| sink.flush())
                .map_err(|e| Failure::Io(format!("{}: {e}", tmp.display())))?;
            return Ok((c.config, c.report));
        }
        // The output streams to disk tensor by tensor.
        let (config, report, _) = match kind {
            // A .pth's tensors are copied out of the archive: free the file
            // bytes before the output is built.
            InputKind::Pth => {
                let sd = read_pth(&bytes, &opts.select, &opts.pth_limits)?;
                drop(bytes);
                convert_state_dict_to(sd, sha, &opts, sink)?
            }
            InputKind::Safetensors => convert_state_dict_to(read_source(&bytes, kind, &opts)?, sha, &opts, sink)?,
        };
        Ok((config, report))
    })();
    let (config, report) = match result {
        Ok(r) => r,
        Err(e) => {
            // Best effort: the partial file may not exist.
            let _ = std::fs::remove_file(&tmp);
            return Err(e);
        }
    };
    std::fs::rename(&tmp, output).map_err(|e| Failure::Io(format!("{}: {e}", output.display())))?;
    sayln!("{} -> {}", input.display(), output.display());
    sayln!("{report}");
    sayln!("module set: {}", config.modules.module_set());
    for line in converters::inspect::describe_config(&config).lines() {
        sayln!("  {line}");
    }
    sayln!("converted in {:.2} s", t0.elapsed().as_secs_f64());
    Ok(())
}

fn run_inspect(path: &Path, opts: &ConvertOptions) -> Result<bool, Failure> {
    let bytes = read_file(path)?;
    let kind = kind_of(&bytes, path)?;
    let report = inspect(&bytes, kind, opts)?;
    say!("{report}");
    let ok = !matches!(report.validation, Some(Err(_)))
        && !matches!(report.engine_load, Some(Err(_)))
        && !matches!(report.convertible, Some(Err(_)))
        && report.config.is_ok();
    Ok(ok)
}

fn run(args: &[String]) -> Result<bool, Failure> {
    let Some((cmd, rest)) = args.split_first() else {
        return Err(Usage("missing command".into()).into());
    };
    match cmd.as_str() {
        "-h" | "--help" | "help" => {
            say!("{USAGE}");
            Ok(true)
        }
        "-V" | "--version" => {
            sayln!("gaze-detr-convert {}", env!("CARGO_PKG_VERSION"));
            Ok(true)
        }
        "convert" => {
            let p = parse_args(rest)?;
            let [input, output] = p.positional.as_slice() else {
                return Err(Usage(format!("convert takes IN and OUT, got {} argument(s)", p.positional.len())).into());
            };
            run_convert(Path::new(input), Path::new(output), p.opts)?;
            Ok(true)
        }
        "prepack" => {
            // A converted (plain) file to a prepacked one: `--layout packed`
            // for a file converted already.
            let no_winograd = rest.iter().any(|a| a == "--no-winograd");
            let pos: Vec<&String> = rest.iter().filter(|a| *a != "--no-winograd").collect();
            let [input, output] = pos.as_slice() else {
                return Err(Usage(format!("prepack takes CONVERTED and OUT, got {} argument(s)", pos.len())).into());
            };
            let t0 = Instant::now();
            let bytes = read_file(Path::new(input.as_str()))?;
            let packed = converters::prepack(&bytes, !no_winograd)?;
            std::fs::write(output.as_str(), &packed).map_err(|e| Failure::Io(format!("{output}: {e}")))?;
            sayln!("{input} -> {output} (prepacked, {} bytes) in {:.2} s", packed.len(), t0.elapsed().as_secs_f64());
            Ok(true)
        }
        "inspect" => {
            let p = parse_args(rest)?;
            let [file] = p.positional.as_slice() else {
                return Err(Usage(format!("inspect takes one FILE, got {} argument(s)", p.positional.len())).into());
            };
            run_inspect(Path::new(file), &p.opts)
        }
        other => Err(Usage(format!("unknown command `{other}`")).into()),
    }
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match run(&args) {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(1),
        Err(Failure::Usage(Usage(m))) => {
            complain!("error: {m}\n\n{USAGE}");
            ExitCode::from(2)
        }
        Err(Failure::Convert(e)) => {
            complain!("error: {e}");
            ExitCode::from(1)
        }
        Err(Failure::Io(m)) => {
            complain!("error: {m}");
            ExitCode::from(1)
        }
    }
}
