//! The `gaze-detr` command line. Arguments are parsed with std only (four
//! subcommands with `--flag value` options do not justify a dependency).

use std::collections::{HashMap, HashSet};
use std::path::PathBuf;

use crate::detect::{DetectArgs, DEFAULT_OUT_DIR, DEFAULT_THRESHOLD};
use crate::dump::DumpArgs;
use crate::error::{Error, Result};
use crate::eval::{DetSource, EvalArgs};
use crate::frames::Window;

/// Top-level usage.
pub const USAGE: &str = "\
gaze-detr: Gaze-DETR inference on the desk

usage:
  gaze-detr detect --weights W IMAGE|DIR... [--out-dir D] [--threshold T] [--draw]
                   [--priority-map] [--threads N] [--json FILE] [--window LO:HI]
  gaze-detr eval   --annotations GT.json (--weights W --images DIR | --detections DETS.json)
                   [--threshold T] [--report FILE.json] [--pr-csv FILE] [--pr-png FILE]
  gaze-detr dump   --weights W IMAGE --out stages.safetensors
  gaze-detr info   W
  gaze-detr bench  --weights W [--threads N] [--iters N] [--json]
  gaze-detr watch  --weights W SOURCE --events FILE.jsonl [--raw WxH] [--fps F] [--realtime] [--draw DIR]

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

fn threads(p: &Parsed) -> Result<usize> {
    match p.value("--threads") {
        None => Ok(1),
        Some(v) => {
            let n: usize = v.trim().parse().map_err(|_| Error::usage(format!("--threads: `{v}` is not a whole number")))?;
            if n == 0 {
                // 0: one thread per available core.
                Ok(std::thread::available_parallelism().map_or(1, |n| n.get()))
            } else if n > 1024 {
                Err(Error::usage(format!("--threads {n} is more than 1024")))
            } else {
                Ok(n)
            }
        }
    }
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
            eprintln!("gaze-detr: error: {e}");
            e.exit_code
        }
    }
}

fn dispatch(args: &[String]) -> Result<u8> {
    let Some(cmd) = args.first() else {
        eprintln!("{USAGE}");
        return Err(Error::usage("no command given"));
    };
    let rest = &args[1..];
    let usage = match cmd.as_str() {
        "detect" => crate::detect::USAGE,
        "eval" => crate::eval::USAGE,
        "dump" => crate::dump::USAGE,
        "info" => crate::info::USAGE,
        "bench" => crate::bench::USAGE,
        "watch" => crate::watch::USAGE,
        "help" | "--help" | "-h" => {
            println!("{USAGE}");
            return Ok(0);
        }
        "--version" | "-V" => {
            println!("gaze-detr {} (engine {})", env!("CARGO_PKG_VERSION"), engine_core::SPEC_VERSION);
            return Ok(0);
        }
        other => return Err(Error::usage(format!("unknown command `{other}`\n\n{USAGE}"))),
    };
    if wants_help(rest) {
        println!("{usage}");
        return Ok(0);
    }
    match cmd.as_str() {
        "detect" => {
            let p = parse(
                rest,
                &["--weights", "--out-dir", "--threshold", "--threads", "--json", "--window", "--annotations"],
                &["--draw", "--priority-map", "--no-winograd"],
                "detect",
            )?;
            let args = DetectArgs {
                weights: require(&p, "--weights", "detect")?,
                inputs: p.positional.iter().map(PathBuf::from).collect(),
                out_dir: p.path("--out-dir").unwrap_or_else(|| PathBuf::from(DEFAULT_OUT_DIR)),
                threshold: threshold(&p)?,
                draw: p.has("--draw"),
                priority_map: p.has("--priority-map"),
                threads: threads(&p)?,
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
        "watch" => {
            let p = parse(
                rest,
                &["--weights", "--events", "--raw", "--fps", "--draw", "--threads", "--threshold", "--window", "--annotations", "--report"],
                &["--realtime"],
                "watch",
            )?;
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
            // --threads: threads within one frame; default all cores.
            let threads = match p.value("--threads") {
                None => std::thread::available_parallelism().map_or(1, |n| n.get()),
                Some(_) => threads(&p)?,
            };
            let args = crate::watch::WatchArgs {
                weights: require(&p, "--weights", "watch")?,
                source,
                raw: p.value("--raw").map(crate::frame_source::parse_size).transpose()?,
                events: require(&p, "--events", "watch")?,
                fps,
                realtime: p.has("--realtime"),
                draw: p.path("--draw"),
                threads,
                threshold,
                window: window(&p)?,
                annotations: p.path("--annotations"),
                report: p.path("--report"),
                tracker: engine_core::TrackerConfig { min_score: threshold, birth_score: threshold, ..Default::default() },
            };
            Ok(crate::watch::watch(&args)?.exit_code())
        }
        "bench" => {
            let p = parse(rest, &["--weights", "--threads", "--iters", "--kernels", "--image"], &["--json", "--no-winograd"], "bench")?;
            let iters = match p.value("--iters") {
                None => 5,
                Some(v) => v.trim().parse().map_err(|_| Error::usage(format!("--iters: `{v}` is not a whole number")))?,
            };
            let args = crate::bench::BenchArgs {
                weights: require(&p, "--weights", "bench")?,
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
        "dump" => {
            let p = parse(rest, &["--weights", "--out", "--window"], &[], "dump")?;
            let image = match p.positional.as_slice() {
                [one] => PathBuf::from(one),
                [] => return Err(Error::usage("`dump` needs an IMAGE (see `gaze-detr dump --help`)")),
                _ => return Err(Error::usage("`dump` takes exactly one IMAGE")),
            };
            let args = DumpArgs {
                weights: require(&p, "--weights", "dump")?,
                image,
                out: require(&p, "--out", "dump")?,
                window: window(&p)?,
            };
            crate::dump::dump(&args)?;
            Ok(0)
        }
        "eval" => {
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
                    "--window",
                ],
                &[],
                "eval",
            )?;
            if let Some(x) = p.positional.first() {
                return Err(Error::usage(format!("`eval` takes no positional argument (got `{x}`)")));
            }
            let source = match (p.path("--detections"), p.path("--weights"), p.path("--images")) {
                (Some(d), None, None) => DetSource::File(d),
                (None, Some(weights), Some(images)) => DetSource::Model { weights, images },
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
                window: window(&p)?,
            };
            crate::eval::eval(&args)?;
            Ok(0)
        }
        _ => {
            let p = parse(rest, &["--weights"], &[], "info")?;
            let w = match (p.positional.as_slice(), p.path("--weights")) {
                ([one], None) => PathBuf::from(one),
                ([], Some(w)) => w,
                ([], None) => return Err(Error::usage("`info` needs a weight file: gaze-detr info W")),
                _ => return Err(Error::usage("`info` takes exactly one weight file")),
            };
            crate::info::info(&w)?;
            Ok(0)
        }
    }
}
