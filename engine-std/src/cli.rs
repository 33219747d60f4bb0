//! The `gaze-detr` command line: one table of subcommands (`COMMANDS`),
//! each parsing its own `--flag value` options with std only (a handful of
//! subcommands do not justify a dependency).

use std::collections::{HashMap, HashSet};
use std::path::PathBuf;

use crate::detect::{DetectArgs, DEFAULT_OUT_DIR, DEFAULT_THRESHOLD};
use crate::dump::DumpArgs;
use crate::error::{Error, Result};
use crate::eval::{DetSource, EvalArgs};
use crate::frames::Window;
use crate::model_file::Weights;

/// Top-level usage.
pub const USAGE: &str = "\
gaze-detr: Gaze-DETR inference on the desk

usage:
  gaze-detr detect --weights W IMAGE|DIR... [--out-dir D] [--threshold T] [--draw]
                   [--priority-map] [--threads N] [--parallel-frames N] [--json FILE]
                   [--window LO:HI]
  gaze-detr eval   --annotations GT.json (--weights W --images DIR | --detections DETS.json)
                   [--threshold T] [--report FILE.json] [--pr-csv FILE] [--pr-png FILE]
  gaze-detr dump   --weights W IMAGE --out stages.safetensors
  gaze-detr info   W
  gaze-detr bench  --weights W [--threads N] [--iters N] [--json]
  gaze-detr watch  --weights W SOURCE --events FILE.jsonl [--raw WxH] [--fps F] [--realtime]
                   [--draw DIR] [--threads N] [--annotations GT.json] [--report FILE.json]
  gaze-detr priority-targets --annotations GT.json --out TARGETS.safetensors
                   [--scheme box|real-gaze|pseudo-gaze] [--grid HxW] [--fixations FIX.json] ...
  gaze-detr simulate-fixations --annotations GT.json --out FIX.json [--seed N]

--threads N is the threads working within one frame (default: one per core);
--parallel-frames N runs N frames at once, each with --threads threads (1).
A weight file must be a regular file; --allow-special-weights reads a pipe or
device (at most the size its header declares).
`gaze-detr COMMAND --help` describes a command. Weight files are written by
`gaze-detr-convert convert CHECKPOINT OUT`.";

struct Parsed {
    positional: Vec<String>,
    values: HashMap<&'static str, String>,
    switches: HashSet<&'static str>,
}

impl Parsed {
    fn value(&self, k: &str) -> Option<&str> {
        self.values.get(k).map(String::as_str)
    }
    fn path(&self, k: &str) -> Option<PathBuf> {
        self.value(k).map(PathBuf::from)
    }
    fn has(&self, k: &str) -> bool {
        self.switches.contains(k)
    }
}

fn parse(args: &[String], valued: &[&'static str], switches: &[&'static str], cmd: &str) -> Result<Parsed> {
    let mut p = Parsed { positional: Vec::new(), values: HashMap::new(), switches: HashSet::new() };
    let mut i = 0;
    let mut only_positional = false;
    while i < args.len() {
        let arg = &args[i];
        i += 1;
        if only_positional || !arg.starts_with("--") || arg == "-" {
            p.positional.push(arg.clone());
            continue;
        }
        if arg == "--" {
            only_positional = true;
            continue;
        }
        let (flag, inline) = match arg.split_once('=') {
            Some((f, v)) => (f, Some(v.to_string())),
            None => (arg.as_str(), None),
        };
        if let Some(&s) = switches.iter().find(|&&s| s == flag) {
            if inline.is_some() {
                return Err(Error::usage(format!("{flag} takes no value (see `gaze-detr {cmd} --help`)")));
            }
            p.switches.insert(s);
            continue;
        }
        let Some(&k) = valued.iter().find(|&&k| k == flag) else {
            return Err(Error::usage(format!("unknown option {flag} for `{cmd}` (see `gaze-detr {cmd} --help`)")));
        };
        let v = match inline {
            Some(v) => v,
            None => {
                let v = args.get(i).ok_or_else(|| Error::usage(format!("{flag} needs a value")))?;
                i += 1;
                v.clone()
            }
        };
        p.values.insert(k, v);
    }
    Ok(p)
}

fn threshold(p: &Parsed) -> Result<f32> {
    match p.value("--threshold") {
        None => Ok(DEFAULT_THRESHOLD),
        Some(v) => {
            let t: f32 = v.trim().parse().map_err(|_| Error::usage(format!("--threshold: `{v}` is not a number")))?;
            if !(t.is_finite() && (0.0..=1.0).contains(&t)) {
                return Err(Error::usage(format!("--threshold must be within 0..1, got {v}")));
            }
            Ok(t)
        }
    }
}

/// Largest thread count accepted by `--threads` and `--parallel-frames`.
const MAX_THREADS: usize = 1024;

/// One thread per available core.
fn all_cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// A thread count: `default` when absent, 0 for one per core.
fn count(p: &Parsed, flag: &str, default: usize) -> Result<usize> {
    match p.value(flag) {
        None => Ok(default),
        Some(v) => {
            let n: usize =
                v.trim().parse().map_err(|_| Error::usage(format!("{flag}: `{v}` is not a whole number")))?;
            if n == 0 {
                Ok(all_cores())
            } else if n > MAX_THREADS {
                Err(Error::usage(format!("{flag} {n} is more than {MAX_THREADS}")))
            } else {
                Ok(n)
            }
        }
    }
}

/// `--threads N`: threads working within one frame (latency); default one
/// per available core.
fn threads(p: &Parsed) -> Result<usize> {
    count(p, "--threads", all_cores())
}

/// `--parallel-frames N`: frames run at once, each with its own workspace
/// and `--threads` threads; default 1.
fn parallel_frames(p: &Parsed) -> Result<usize> {
    count(p, "--parallel-frames", 1)
}

/// The weight file of `--weights` (or `path`), with `--allow-special-weights`.
fn weights_arg(p: &Parsed, path: PathBuf) -> Weights {
    Weights { path, allow_special: p.has(ALLOW_SPECIAL) }
}

fn window(p: &Parsed) -> Result<Option<Window>> {
    p.value("--window").map(Window::parse).transpose()
}

fn require(p: &Parsed, k: &str, cmd: &str) -> Result<PathBuf> {
    p.path(k).ok_or_else(|| Error::usage(format!("`{cmd}` needs {k} (see `gaze-detr {cmd} --help`)")))
}

fn wants_help(args: &[String]) -> bool {
    args.iter().take_while(|a| a.as_str() != "--").any(|a| a == "--help" || a == "-h")
}

/// Run the tool on `args` (without the program name); returns the exit
/// status. Errors are printed on stderr.
pub fn run(args: &[String]) -> u8 {
    match dispatch(args) {
        Ok(code) => code,
        Err(e) => {
            crate::errln!("gaze-detr: error: {e}");
            e.exit_code
        }
    }
}

/// A subcommand: its name, its usage text and what runs it (on the
/// arguments after the name).
struct Command {
    name: &'static str,
    usage: &'static str,
    run: fn(&[String]) -> Result<u8>,
}

/// Every subcommand, in the order of [`USAGE`].
const COMMANDS: &[Command] = &[
    Command { name: "detect", usage: crate::detect::USAGE, run: run_detect },
    Command { name: "eval", usage: crate::eval::USAGE, run: run_eval },
    Command { name: "dump", usage: crate::dump::USAGE, run: run_dump },
    Command { name: "info", usage: crate::info::USAGE, run: run_info },
    Command { name: "bench", usage: crate::bench::USAGE, run: run_bench },
    Command { name: "watch", usage: crate::watch::USAGE, run: run_watch },
    Command { name: "priority-targets", usage: crate::priority_targets::USAGE, run: run_priority_targets },
    Command { name: "simulate-fixations", usage: crate::simulated_observers::USAGE, run: run_simulate_fixations },
];

fn dispatch(args: &[String]) -> Result<u8> {
    let Some(cmd) = args.first() else {
        return Err(Error::usage(format!("no command given\n\n{USAGE}")));
    };
    let rest = &args[1..];
    match cmd.as_str() {
        "help" | "--help" | "-h" => {
            crate::outln!("{USAGE}");
            Ok(0)
        }
        "--version" | "-V" => {
            crate::outln!("gaze-detr {} (engine {})", env!("CARGO_PKG_VERSION"), engine_core::SPEC_VERSION);
            Ok(0)
        }
        name => match COMMANDS.iter().find(|c| c.name == name) {
            Some(c) if wants_help(rest) => {
                crate::outln!("{}", c.usage);
                Ok(0)
            }
            Some(c) => (c.run)(rest),
            None => Err(Error::usage(format!("unknown command `{name}`\n\n{USAGE}"))),
        },
    }
}

/// The switch every command that reads a weight file accepts.
const ALLOW_SPECIAL: &str = "--allow-special-weights";

fn run_detect(rest: &[String]) -> Result<u8> {
    let p = parse(
        rest,
        &[
            "--weights",
            "--out-dir",
            "--threshold",
            "--threads",
            "--parallel-frames",
            "--json",
            "--window",
            "--annotations",
        ],
        &["--draw", "--priority-map", "--no-winograd", ALLOW_SPECIAL],
        "detect",
    )?;
    let args = DetectArgs {
        weights: weights_arg(&p, require(&p, "--weights", "detect")?),
        inputs: p.positional.iter().map(PathBuf::from).collect(),
        out_dir: p.path("--out-dir").unwrap_or_else(|| PathBuf::from(DEFAULT_OUT_DIR)),
        threshold: threshold(&p)?,
        draw: p.has("--draw"),
        priority_map: p.has("--priority-map"),
        threads: threads(&p)?,
        parallel_frames: parallel_frames(&p)?,
        json: p.path("--json"),
        window: window(&p)?,
        annotations: p.path("--annotations"),
        winograd: !p.has("--no-winograd"),
    };
    if args.inputs.is_empty() {
        return Err(Error::usage("`detect` needs at least one IMAGE or DIR (see `gaze-detr detect --help`)"));
    }
    Ok(crate::detect::detect(&args)?.exit_code())
}

fn run_bench(rest: &[String]) -> Result<u8> {
    let p = parse(
        rest,
        &["--weights", "--threads", "--iters", "--kernels", "--image"],
        &["--json", "--no-winograd", ALLOW_SPECIAL],
        "bench",
    )?;
    let iters = match p.value("--iters") {
        None => 5,
        Some(v) => v.trim().parse().map_err(|_| Error::usage(format!("--iters: `{v}` is not a whole number")))?,
    };
    let args = crate::bench::BenchArgs {
        weights: weights_arg(&p, require(&p, "--weights", "bench")?),
        threads: threads(&p)?,
        iters,
        kernels: crate::bench::parse_kernels(p.value("--kernels"))?,
        image: p.path("--image"),
        json: p.has("--json"),
        winograd: !p.has("--no-winograd"),
    };
    crate::bench::bench(&args)?;
    Ok(0)
}

fn run_dump(rest: &[String]) -> Result<u8> {
    let p = parse(rest, &["--weights", "--out", "--window", "--kernels"], &[ALLOW_SPECIAL], "dump")?;
    let image = match p.positional.as_slice() {
        [one] => PathBuf::from(one),
        [] => return Err(Error::usage("`dump` needs an IMAGE (see `gaze-detr dump --help`)")),
        _ => return Err(Error::usage("`dump` takes exactly one IMAGE")),
    };
    let args = DumpArgs {
        weights: weights_arg(&p, require(&p, "--weights", "dump")?),
        image,
        out: require(&p, "--out", "dump")?,
        window: window(&p)?,
        kernels: crate::bench::parse_kernels(p.value("--kernels"))?,
    };
    crate::dump::dump(&args)?;
    Ok(0)
}

fn run_eval(rest: &[String]) -> Result<u8> {
    let p = parse(
        rest,
        &[
            "--annotations",
            "--weights",
            "--images",
            "--detections",
            "--threshold",
            "--report",
            "--pr-csv",
            "--pr-png",
            "--threads",
            "--parallel-frames",
            "--window",
        ],
        &[ALLOW_SPECIAL],
        "eval",
    )?;
    if let Some(x) = p.positional.first() {
        return Err(Error::usage(format!("`eval` takes no positional argument (got `{x}`)")));
    }
    let source = match (p.path("--detections"), p.path("--weights"), p.path("--images")) {
        (Some(d), None, None) => DetSource::File(d),
        (None, Some(w), Some(images)) => DetSource::Model { weights: weights_arg(&p, w), images },
        (Some(_), _, _) => return Err(Error::usage("give either --detections or --weights with --images, not both")),
        _ => {
            return Err(Error::usage(
                "`eval` needs --detections DETS.json, or --weights W with --images DIR (see `gaze-detr eval --help`)",
            ))
        }
    };
    let args = EvalArgs {
        annotations: require(&p, "--annotations", "eval")?,
        source,
        threshold: threshold(&p)?,
        report: p.path("--report"),
        pr_csv: p.path("--pr-csv"),
        pr_png: p.path("--pr-png"),
        threads: threads(&p)?,
        parallel_frames: parallel_frames(&p)?,
        window: window(&p)?,
    };
    crate::eval::eval(&args)?;
    Ok(0)
}

fn run_info(rest: &[String]) -> Result<u8> {
    let p = parse(rest, &["--weights"], &[ALLOW_SPECIAL], "info")?;
    let w = match (p.positional.as_slice(), p.path("--weights")) {
        ([one], None) => PathBuf::from(one),
        ([], Some(w)) => w,
        ([], None) => return Err(Error::usage("`info` needs a weight file: gaze-detr info W")),
        _ => return Err(Error::usage("`info` takes exactly one weight file")),
    };
    crate::info::info(&weights_arg(&p, w))?;
    Ok(0)
}

fn run_watch(rest: &[String]) -> Result<u8> {
    let valued = [
        "--weights",
        "--events",
        "--raw",
        "--fps",
        "--draw",
        "--threads",
        "--threshold",
        "--window",
        "--annotations",
        "--report",
        "--temporal-priority",
        "--blend-alpha",
    ];
    let p = parse(rest, &valued, &["--realtime", ALLOW_SPECIAL], "watch")?;
    let source = match p.positional.as_slice() {
        [one] => one.clone(),
        [] => return Err(Error::usage("`watch` needs a SOURCE (see `gaze-detr watch --help`)")),
        _ => return Err(Error::usage("`watch` takes one SOURCE (a folder, a quoted glob, a file or -)")),
    };
    let fps = match p.value("--fps") {
        None => None,
        Some(v) => match v.trim().parse::<f64>() {
            Ok(f) if f.is_finite() && f > 0.0 && f <= 10000.0 => Some(f),
            _ => return Err(Error::usage(format!("--fps: `{v}` is not a frame rate in (0, 10000]"))),
        },
    };
    let threshold = threshold(&p)?;
    let temporal = match p.value("--temporal-priority") {
        None => crate::watch::TemporalMode::Off,
        Some(v) => crate::watch::TemporalMode::parse(v.trim()).ok_or_else(|| {
            Error::usage(format!("--temporal-priority: `{v}` is not one of anchors, blend, both, off"))
        })?,
    };
    let blend_alpha = match p.value("--blend-alpha") {
        None => crate::watch::DEFAULT_BLEND_ALPHA,
        Some(v) => match v.trim().parse::<f32>() {
            Ok(a) if (0.0..=1.0).contains(&a) => a,
            _ => return Err(Error::usage(format!("--blend-alpha: `{v}` is not a number in [0, 1]"))),
        },
    };
    if p.value("--blend-alpha").is_some() && !temporal.blends() {
        // An alpha that nothing reads would silently run another experiment
        // than the one asked for.
        return Err(Error::usage("--blend-alpha needs --temporal-priority blend or both".to_string()));
    }
    let args = crate::watch::WatchArgs {
        weights: weights_arg(&p, require(&p, "--weights", "watch")?),
        source,
        raw: p.value("--raw").map(crate::frame_source::parse_size).transpose()?,
        events: require(&p, "--events", "watch")?,
        fps,
        realtime: p.has("--realtime"),
        draw: p.path("--draw"),
        threads: threads(&p)?,
        threshold,
        window: window(&p)?,
        annotations: p.path("--annotations"),
        report: p.path("--report"),
        tracker: engine_core::TrackerConfig { min_score: threshold, birth_score: threshold, ..Default::default() },
        temporal,
        blend_alpha,
    };
    Ok(crate::watch::watch(&args)?.exit_code())
}

/// A number option: `default` when absent.
fn number<T: std::str::FromStr>(p: &Parsed, flag: &str, default: T) -> Result<T> {
    match p.value(flag) {
        None => Ok(default),
        Some(v) => v.trim().parse().map_err(|_| Error::usage(format!("{flag}: `{v}` is not a valid number"))),
    }
}

fn no_positional(p: &Parsed, cmd: &str) -> Result<()> {
    match p.positional.first() {
        Some(x) => Err(Error::usage(format!("`{cmd}` takes no positional argument (got `{x}`)"))),
        None => Ok(()),
    }
}

fn run_priority_targets(rest: &[String]) -> Result<u8> {
    use crate::priority_targets::{pseudo_gaze, real_gaze, Grid, PriorityArgs, Scheme};
    let cmd = "priority-targets";
    let p = parse(
        rest,
        &[
            "--annotations",
            "--out",
            "--scheme",
            "--grid",
            "--fixations",
            "--sigma-g",
            "--paired-annotations",
            "--paired-fixations",
            "--size-bins",
            "--min-pool",
            "--rho",
            "--max-gap",
            "--sigma-p",
            "--seed",
        ],
        &[],
        cmd,
    )?;
    no_positional(&p, cmd)?;
    let dflt = pseudo_gaze::PseudoParams::default();
    let pool_d = pseudo_gaze::PoolParams::default();
    let paired = match (p.path("--paired-annotations"), p.path("--paired-fixations")) {
        (Some(a), Some(f)) => Some((a, f)),
        (None, None) => None,
        _ => return Err(Error::usage("--paired-annotations and --paired-fixations go together")),
    };
    let args = PriorityArgs {
        annotations: require(&p, "--annotations", cmd)?,
        scheme: Scheme::parse(p.value("--scheme").unwrap_or("box"))?,
        out: require(&p, "--out", cmd)?,
        grid: p.value("--grid").map_or(Ok(Grid::DEFAULT), Grid::parse)?,
        fixations: p.path("--fixations"),
        sigma_g: number(&p, "--sigma-g", real_gaze::DEFAULT_SIGMA_G)?,
        paired,
        pseudo: pseudo_gaze::PseudoParams {
            rho: number(&p, "--rho", dflt.rho)?,
            max_gap: number(&p, "--max-gap", dflt.max_gap)?,
            sigma_p: number(&p, "--sigma-p", dflt.sigma_p)?,
            seed: number(&p, "--seed", dflt.seed)?,
        },
        pool: pseudo_gaze::PoolParams {
            edges: p.value("--size-bins").map_or(Ok(pool_d.edges), pseudo_gaze::PoolParams::parse_edges)?,
            min_pool: number(&p, "--min-pool", pool_d.min_pool)?,
        },
    };
    crate::priority_targets::run(&args)?;
    Ok(0)
}

fn run_simulate_fixations(rest: &[String]) -> Result<u8> {
    let cmd = "simulate-fixations";
    let p = parse(rest, &["--annotations", "--out", "--seed", "--frame-ms"], &[], cmd)?;
    no_positional(&p, cmd)?;
    let mut model = crate::simulated_observers::ObserverModel::default();
    model.frame_ms = number(&p, "--frame-ms", model.frame_ms)?;
    if !(model.frame_ms.is_finite() && (1.0..=60000.0).contains(&model.frame_ms)) {
        return Err(Error::usage(format!("--frame-ms must be within 1..=60000, got {}", model.frame_ms)));
    }
    let args = crate::simulated_observers::SimulateArgs {
        annotations: require(&p, "--annotations", cmd)?,
        out: require(&p, "--out", cmd)?,
        seed: number(&p, "--seed", 0)?,
        model,
    };
    crate::simulated_observers::run(&args)?;
    Ok(0)
}
