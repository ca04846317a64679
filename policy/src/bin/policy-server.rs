//! Serve a checkpoint over the policy protocol (docs/POLICY_PROTOCOL.md), with no Python
//! in the process: the path a real robot's controller would use.
//!
//!     cargo run --release --bin policy-server -- --checkpoint DIR --listen 127.0.0.1:5555
//!
//! Each connection gets its own copy of the policy (its own sampling stream) on a thread of
//! its own; `--threads` sets libtorch's intra-op pool, shared by all of them.

use std::net::TcpListener;
use std::path::PathBuf;
use std::process::ExitCode;

use chained_policy::protocol::{policy_info, serve_connection, ServeSettings};

const USAGE: &str = "usage: policy-server --checkpoint DIR [--listen HOST:PORT] [--threads N] \
[--ghost-points S1 S2 S3] [--sampling-steps N|ddpm] [--blend-ends]

  --checkpoint DIR     a checkpoint folder written by `harness train`
  --listen HOST:PORT   where to accept connections (default 127.0.0.1:5555; port 0 picks a free one)
  --threads N          libtorch intra-op threads (default 1; one per core the server may use)
  --ghost-points       ghost points per stage at inference (default: the checkpoint's config)
  --sampling-steps     N deterministic DDIM steps, or ddpm for all K steps (default: the checkpoint's)
  --blend-ends         bend sampled segments to their held ends (diffuser.blend_ends)

Prints `listening on HOST:PORT` on stdout once it accepts connections.";

struct Args {
    checkpoint: PathBuf,
    listen: String,
    threads: i32,
    settings: ServeSettings,
}

fn parse(mut argv: impl Iterator<Item = String>) -> Result<Args, String> {
    let (mut checkpoint, mut listen, mut threads, mut settings) = (None, "127.0.0.1:5555".to_string(), 1, ServeSettings::default());
    fn value(argv: &mut impl Iterator<Item = String>, flag: &str) -> Result<String, String> {
        argv.next().ok_or_else(|| format!("{flag} needs a value"))
    }
    while let Some(a) = argv.next() {
        match a.as_str() {
            "--checkpoint" => checkpoint = Some(PathBuf::from(value(&mut argv, &a)?)),
            "--listen" => listen = value(&mut argv, &a)?,
            "--threads" => {
                let v = value(&mut argv, &a)?;
                threads = v.parse().ok().filter(|&n| n >= 1).ok_or(format!("--threads {v}: a whole number >= 1"))?;
            }
            "--ghost-points" => {
                let mut g = [0i64; 3];
                for slot in g.iter_mut() {
                    let v = value(&mut argv, &a)?;
                    *slot = v.parse().map_err(|_| format!("--ghost-points: {v} is not a whole number"))?;
                }
                settings.ghost_points = Some(g);
            }
            "--sampling-steps" => {
                let v = value(&mut argv, &a)?;
                settings.sampling_steps =
                    Some(if v == "ddpm" { None } else { Some(v.parse().map_err(|_| format!("--sampling-steps {v}: a number of DDIM steps or ddpm"))?) });
            }
            "--blend-ends" => settings.blend_ends = true,
            "-h" | "--help" => return Err(String::new()),
            other => return Err(format!("unknown argument {other:?}")),
        }
    }
    let checkpoint = checkpoint.ok_or("--checkpoint DIR is required")?;
    Ok(Args { checkpoint, listen, threads, settings })
}

fn main() -> ExitCode {
    let args = match parse(std::env::args().skip(1)) {
        Ok(a) => a,
        Err(m) if m.is_empty() => {
            println!("{USAGE}");
            return ExitCode::SUCCESS;
        }
        Err(m) => {
            eprintln!("policy-server: {m}\n{USAGE}");
            return ExitCode::from(2);
        }
    };
    tch::set_num_threads(args.threads);
    // load once before listening: a bad checkpoint or setting fails here, with its reason
    let policy = match args.settings.load(&args.checkpoint) {
        Ok(p) => p,
        Err(e) => {
            eprintln!("policy-server: {e}");
            return ExitCode::from(2);
        }
    };
    let info = policy_info(&policy, &args.settings);
    drop(policy);
    let listener = match TcpListener::bind(&args.listen) {
        Ok(l) => l,
        Err(e) => {
            eprintln!("policy-server: cannot listen on {}: {e}", args.listen);
            return ExitCode::from(2);
        }
    };
    let addr = listener.local_addr().map(|a| a.to_string()).unwrap_or_else(|_| args.listen.clone());
    eprintln!(
        "policy-server: {} checkpoint {} ({}, {} steps), {} thread(s)",
        info.method,
        args.checkpoint.display(),
        info.checkpoint_hash,
        info.steps_done,
        args.threads
    );
    println!("listening on {addr}");
    use std::io::Write;
    let _ = std::io::stdout().flush();
    let server = format!("chained-policy policy-server {}", env!("CARGO_PKG_VERSION"));
    for stream in listener.incoming() {
        let mut stream = match stream {
            Ok(s) => s,
            Err(e) => {
                eprintln!("policy-server: accept failed: {e}");
                continue;
            }
        };
        let _ = stream.set_nodelay(true);
        let (checkpoint, settings, server) = (args.checkpoint.clone(), args.settings.clone(), server.clone());
        std::thread::spawn(move || {
            let peer = stream.peer_addr().map(|a| a.to_string()).unwrap_or_default();
            if let Err(e) = serve_connection(&mut stream, &checkpoint, &settings, &server) {
                eprintln!("policy-server: connection {peer} ended: {e}");
            }
        });
    }
    ExitCode::SUCCESS
}
