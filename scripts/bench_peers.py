#!/usr/bin/env python3
"""bench_peers.py -- side-by-side CPU latency of legible, onnxruntime and tract.

What it does
------------
Runs the same ONNX models through three engines, each driven by a runner
process with the CLI contract of `legible bench`:

    RUNNER MODEL... --batch 1,8,64,256 --json [--warmup-ms N] [--iters N] [--threads T]

which prints one JSON object per batch size:

    {"model": ..., "engine": "onnxruntime"|"tract"|"legible", "batch": B,
     "median_us": ..., "p99_us": ..., "rows_per_s": ..., "threads": T}

The runners are

* onnxruntime: scripts/peers/ort_runner.py, run by the scratch venv's Python
  (InferenceSession, intra_op_num_threads=T, inter_op_num_threads=1,
  ORT_ENABLE_ALL, each sess.run timed with perf_counter_ns after warm-up);
* tract: a small Rust crate `tract-runner` (tract-onnx =0.23.10) generated
  from scripts/peers/tract_runner.rs + tract_runner.Cargo.toml; one optimized
  plan per batch size with a concrete input shape, each state.run timed;
* legible: `target/release/legible bench MODEL ...` from this repo
  (`legible bench --policies SET.toml ...` for a policy set).

Inputs are random data of each model's declared input dtype/shape (float32
uniform in [0,1), integer inputs in {0,1}; a symbolic first dim takes the batch
size). With --simd avx2 (legible's AVX2 kernels on an AVX-512 machine) the peers
are shown an AVX2-only CPU too (--peer-simd, default avx2 then): their
process is started with scripts/peers/cpuid_avx2.c preloaded, which hides
AVX-512, AMX and AVX-VNNI from CPUID (Linux CPUID faulting), so onnxruntime's
MLAS and tract pick the kernels an AMD Zen 3 or an Intel laptop gets.
--peer-simd native keeps their AVX-512 kernels. For fairness every engine gets the same --threads (default 1) and the
same batch sizes; every (model, engine) pair runs --rounds times (default 3),
each round a fresh process, the engine order rotating from round to round; the
table reports the median over rounds of each engine's per-round median (and
likewise for p99). The peak resident memory of each runner process (ru_maxrss
as reported by GNU /usr/bin/time, which wait4()s on it; VmHWM polled from
/proc where there is no GNU time) is reported per engine and model, as the max
over rounds.

A policy set (`--set m1.onnx,m2.onnx,...`) is timed as a user of ORT or tract
would serve it: one session/plan per model, each timed call runs all the models
one after another at the given batch size. legible gets the same set as a
policies TOML (`--legible-policies SET.toml`) and runs `legible bench --policies`.

If an engine fails on a model (it cannot load it, or cannot build), the table
says "fails: <first line of its error>" for it instead of aborting.

Output: a markdown table on stdout and in --out-md (default bench_peers.md),
a log-log plot of latency vs batch size per engine, one subplot per model, in
--out-png (default bench_peers.png), and every raw record in --json-out
(default bench_peers.json); all three in the current directory by default.

How to run
----------
    python3 scripts/bench_peers.py MODEL.onnx [MODEL.onnx ...] [options]

    # all fixtures, 1 thread, all engines:
    python3 scripts/bench_peers.py tests/fixtures/onnx/*/legacy.onnx
    # peers only, 2 threads, quick:
    python3 scripts/bench_peers.py /tmp/mlp.onnx --engines onnxruntime,tract \\
        --threads 2 --rounds 1 --batch 1,64
    # a policy set of four models:
    python3 scripts/bench_peers.py --set a.onnx,b.onnx,c.onnx,d.onnx \\
        --legible-policies set.toml

Any python3 (3.8+, standard library only) can start it: it then re-executes
itself under the scratch venv's Python, which has matplotlib for the plot.

What it installs, where
-----------------------
Everything fetched or built for the peers goes to a scratch folder outside the
repo, --scratch (default ~/.cache/legible-peers):

    <scratch>/venv/          python -m venv + `pip install onnxruntime numpy matplotlib`
                             (created once; --ort-spec picks the onnxruntime requirement)
    <scratch>/tract-runner/  Cargo.toml, Cargo.lock, src/main.rs and target/, built with
                             `cargo build --release` (crates.io) when the binary is
                             missing or its sources changed
    <scratch>/cpuid_avx2.so  scripts/peers/cpuid_avx2.c built with `cc` (--peer-simd avx2
                             only): preloaded into the peers so that they see an AVX2-only
                             CPU, as legible does under --simd avx2

The only thing built inside the repo is legible itself: if
target/release/legible is missing (or --rebuild-legible), `cargo build
--release` runs in the repo, as for any other use of legible.
"""
import argparse
import datetime
import hashlib
import json
import os
import platform
import re
import shlex
import shutil
import statistics
import subprocess
import sys
import threading
import time

HERE = os.path.dirname(os.path.abspath(__file__))
PEERS = os.path.join(HERE, "peers")
DEFAULT_REPO = os.path.dirname(HERE)
ENGINES = ("onnxruntime", "tract", "legible")
SHORT = {"onnxruntime": "ORT", "tract": "tract", "legible": "legible"}
TRACT_VERSION_RE = re.compile(r'^tract-onnx\s*=\s*"=?([^"]+)"', re.M)
REEXEC_ENV = "LEGIBLE_BENCH_PEERS_IN_VENV"
CONTENDED = 0.8  # cpu/wall share under which a latency is flagged as measured on a busy machine


def log(msg):
    print(f"[bench_peers] {msg}", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------- args

def parse_args(argv):
    p = argparse.ArgumentParser(
        description="Side-by-side CPU latency benchmark of legible vs onnxruntime and tract.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="See the module docstring (head of this file) for details.")
    p.add_argument("models", nargs="*", help="ONNX models, each benchmarked on its own")
    p.add_argument("--set", action="append", default=[], metavar="M1,M2,...",
                   help="a policy set: comma-separated ONNX models timed one after another per call "
                        "(repeatable)")
    p.add_argument("--legible-policies", action="append", default=[], metavar="SET.toml",
                   help="the policies TOML that legible gets for the --set of the same position")
    p.add_argument("--engines", default=",".join(ENGINES),
                   help="comma-separated subset of onnxruntime,tract,legible (default: all)")
    p.add_argument("--threads", type=int, default=1,
                   help="threads for every engine (default 1); 0: each engine's own default "
                        "(legible: physical cores; onnxruntime: intra_op_num_threads=0, its default)")
    p.add_argument("--simd", default=None, metavar="LEVEL",
                   help="LEGIBLE_SIMD for legible (avx512, avx2, neon, portable): run a lower "
                        "kernel level than the CPU's best, e.g. the AVX2 path on an AVX-512 machine")
    p.add_argument("--peer-simd", choices=("native", "avx2"), default=None,
                   help="what CPU the peers (onnxruntime, tract) see: native, or avx2 (AVX-512, AMX "
                        "and AVX-VNNI hidden from CPUID by scripts/peers/cpuid_avx2.c, so they run "
                        "the kernels an AVX2-only CPU gets); default avx2 with --simd avx2, else native")
    p.add_argument("--batch", default="1,8,64,256", help="batch sizes (default 1,8,64,256)")
    p.add_argument("--rounds", type=int, default=3, help="fresh-process rounds per engine (default 3)")
    p.add_argument("--warmup-ms", type=int, default=200, help="warm-up per batch size (default 200)")
    p.add_argument("--iters", type=int, default=0,
                   help="timed calls per batch size; 0 (default) lets each runner pick about 1 s worth")
    p.add_argument("--timeout-s", type=float, default=900, help="per runner process (default 900)")
    p.add_argument("--scratch", default=os.path.expanduser("~/.cache/legible-peers"),
                   help="where the peers' venv and tract runner live (default ~/.cache/legible-peers)")
    p.add_argument("--repo", default=DEFAULT_REPO, help="the legible repo (default: this script's)")
    p.add_argument("--legible-bin", default=None,
                   help="legible binary (default <repo>/target/release/legible, built if missing)")
    p.add_argument("--rebuild-legible", action="store_true",
                   help="run `cargo build --release` in the repo even if the binary exists")
    p.add_argument("--ort-spec", default="onnxruntime",
                   help="pip requirement for onnxruntime in the scratch venv (default: latest)")
    p.add_argument("--out-md", default="bench_peers.md")
    p.add_argument("--out-png", default="bench_peers.png")
    p.add_argument("--json-out", default="bench_peers.json")
    a = p.parse_args(argv)
    a.engines = [e.strip() for e in a.engines.split(",") if e.strip()]
    bad = [e for e in a.engines if e not in ENGINES]
    if bad or not a.engines:
        p.error(f"--engines: unknown {bad}; pick from {','.join(ENGINES)}")
    try:
        a.batch = [int(b) for b in a.batch.split(",") if b.strip()]
    except ValueError:
        p.error("--batch takes comma-separated integers")
    if not a.batch or min(a.batch) < 1:
        p.error("--batch needs positive sizes")
    if a.threads < 0 or a.rounds < 1:
        p.error("--threads must be >= 0 and --rounds >= 1")
    if not a.models and not a.set:
        p.error("give at least one MODEL or --set")
    if len(a.legible_policies) > len(a.set):
        p.error("more --legible-policies than --set")
    a.scratch = os.path.abspath(os.path.expanduser(a.scratch))
    a.repo = os.path.abspath(a.repo)
    if a.peer_simd is None:
        a.peer_simd = "avx2" if (a.simd or "").strip().lower() == "avx2" else "native"
    return a


def inside(path, root):
    path, root = os.path.realpath(path), os.path.realpath(root)
    return path == root or path.startswith(root + os.sep)


# --------------------------------------------------------------------------- setup

def venv_python(scratch):
    return os.path.join(scratch, "venv", "bin", "python")


def ensure_venv(args):
    """Create <scratch>/venv with onnxruntime, numpy, matplotlib (once)."""
    venv = os.path.join(args.scratch, "venv")
    py = venv_python(args.scratch)
    stamp = os.path.join(venv, ".bench_peers_installed")
    want = f"{args.ort_spec} numpy matplotlib"
    if os.path.exists(py) and os.path.exists(stamp) and open(stamp).read().strip() == want:
        return py
    os.makedirs(args.scratch, exist_ok=True)
    if not os.path.exists(py):
        log(f"creating venv {venv}")
        subprocess.run([sys.executable, "-m", "venv", venv], check=True)
    log(f"pip install {want} into {venv}")
    subprocess.run([py, "-m", "pip", "install", "--disable-pip-version-check", "-q",
                    args.ort_spec, "numpy", "matplotlib"], check=True, stdout=sys.stderr)
    with open(stamp, "w") as f:
        f.write(want + "\n")
    return py


def reexec_in_venv(args, argv):
    """Make sure we run under the scratch venv's Python (for matplotlib)."""
    py = venv_python(args.scratch)
    in_venv = os.path.realpath(sys.prefix) == os.path.realpath(os.path.join(args.scratch, "venv"))
    if in_venv:
        return
    if os.environ.get(REEXEC_ENV):
        raise SystemExit(f"re-exec under {py} did not land in its venv (sys.prefix={sys.prefix})")
    ensure_venv(args)
    env = dict(os.environ, **{REEXEC_ENV: "1"})
    os.execve(py, [py, os.path.abspath(__file__)] + argv, env)


def ensure_tract_runner(args):
    """Write and build <scratch>/tract-runner; returns (binary, None) or (None, error)."""
    crate = os.path.join(args.scratch, "tract-runner")
    binary = os.path.join(crate, "target", "release", "tract-runner")
    files = {
        "Cargo.toml": open(os.path.join(PEERS, "tract_runner.Cargo.toml")).read(),
        os.path.join("src", "main.rs"): open(os.path.join(PEERS, "tract_runner.rs")).read(),
    }
    lock_tpl = os.path.join(PEERS, "tract_runner.Cargo.lock")
    digest = hashlib.sha256("\0".join(files[k] for k in sorted(files)).encode()).hexdigest()
    stamp = os.path.join(crate, ".bench_peers_built")
    if os.path.exists(binary) and os.path.exists(stamp) and open(stamp).read().strip() == digest:
        return binary, None
    os.makedirs(os.path.join(crate, "src"), exist_ok=True)
    for rel, text in files.items():
        dst = os.path.join(crate, rel)
        if not os.path.exists(dst) or open(dst).read() != text:
            with open(dst, "w") as f:
                f.write(text)
    if os.path.exists(lock_tpl) and not os.path.exists(os.path.join(crate, "Cargo.lock")):
        shutil.copyfile(lock_tpl, os.path.join(crate, "Cargo.lock"))
    if shutil.which("cargo") is None:
        return None, "cargo not found on PATH"
    log(f"building tract runner in {crate} (cargo build --release; first time takes minutes)")
    env = dict(os.environ, CARGO_TARGET_DIR=os.path.join(crate, "target"))
    r = subprocess.run(["cargo", "build", "--release"], cwd=crate, env=env,
                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    if r.returncode != 0 or not os.path.exists(binary):
        sys.stderr.write(r.stdout[-4000:])
        first = next((l for l in r.stdout.splitlines() if l.startswith("error")), f"exit {r.returncode}")
        return None, f"tract runner build failed: {first}"
    with open(stamp, "w") as f:
        f.write(digest + "\n")
    return binary, None


def ensure_cpuid_shim(args):
    """Build <scratch>/cpuid_avx2.so from scripts/peers/cpuid_avx2.c (when missing or older than
    its source); returns (path, None) or (None, error). Needs CPUID faulting (the `cpuid_fault`
    flag) and a C compiler."""
    try:
        flags = open("/proc/cpuinfo").read()
    except OSError:
        flags = ""
    if not re.search(r"\bcpuid_fault\b", flags):
        return None, ("this CPU (or its hypervisor) has no CPUID faulting (no cpuid_fault in "
                      "/proc/cpuinfo): cannot hide AVX-512 from the peers; use --peer-simd native")
    src = os.path.join(PEERS, "cpuid_avx2.c")
    lib = os.path.join(args.scratch, "cpuid_avx2.so")
    if os.path.exists(lib) and os.path.getmtime(lib) >= os.path.getmtime(src):
        return lib, None
    cc = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if cc is None:
        return None, "no C compiler (cc) to build scripts/peers/cpuid_avx2.c"
    os.makedirs(args.scratch, exist_ok=True)
    r = subprocess.run([cc, "-O2", "-shared", "-fPIC", "-o", lib, src],
                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    if r.returncode != 0:
        return None, f"building cpuid_avx2.so failed: {r.stdout.strip().splitlines()[-1:]}"
    return lib, None


def fma_peak(legible):
    """One thread's measured FMA GFLOP/s per SIMD level (`legible bench --fma-peak`), or None."""
    env = {k: v for k, v in os.environ.items() if k != "LEGIBLE_SIMD"}
    try:
        r = subprocess.run([legible, "bench", "--fma-peak", "--json", "--min-time-ms", "300"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, timeout=60)
        for line in r.stdout.splitlines():
            if line.startswith("{"):
                return json.loads(line).get("fma_peak_gflops")
    except (OSError, subprocess.SubprocessError, ValueError):
        pass
    return None


def ensure_legible(args):
    binary = args.legible_bin or os.path.join(args.repo, "target", "release", "legible")
    if args.legible_bin:
        return (binary, None) if os.path.exists(binary) else (None, f"{binary} not found")
    if os.path.exists(binary) and not args.rebuild_legible:
        return binary, None
    if shutil.which("cargo") is None:
        return None, "cargo not found on PATH"
    log(f"building legible in {args.repo} (cargo build --release)")
    r = subprocess.run(["cargo", "build", "--release"], cwd=args.repo,
                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    if r.returncode != 0 or not os.path.exists(binary):
        sys.stderr.write(r.stdout[-4000:])
        first = next((l for l in r.stdout.splitlines() if l.startswith("error")), f"exit {r.returncode}")
        return None, f"legible build failed: {first}"
    return binary, None


# --------------------------------------------------------------------------- machine

def machine_info(args):
    info = {"cpu_model": platform.processor() or "unknown", "logical_cpus": os.cpu_count()}
    try:
        text = open("/proc/cpuinfo").read()
        m = re.search(r"^model name\s*:\s*(.+)$", text, re.M)
        if m:
            info["cpu_model"] = m.group(1).strip()
        phys = set()
        cores = None
        for block in text.strip().split("\n\n"):
            pid = re.search(r"^physical id\s*:\s*(\d+)", block, re.M)
            cc = re.search(r"^cpu cores\s*:\s*(\d+)", block, re.M)
            phys.add(pid.group(1) if pid else "0")
            if cc:
                cores = int(cc.group(1))
        if cores:
            info["physical_cores"] = cores * len(phys)
        fl = re.search(r"^flags\s*:\s*(.+)$", text, re.M)
        if fl:
            flags = set(fl.group(1).split())
            info["simd"] = " ".join(f for f in ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512_vnni",
                                                "amx_tile") if f in flags)
    except OSError:
        pass
    try:
        info["affinity_cpus"] = len(os.sched_getaffinity(0))
    except AttributeError:
        pass
    try:
        mem = open("/proc/meminfo").read()
        m = re.search(r"^MemTotal:\s*(\d+) kB", mem, re.M)
        if m:
            info["mem_gib"] = round(int(m.group(1)) / 2**20, 1)
    except OSError:
        pass
    info["kernel"] = platform.platform()
    info["python"] = platform.python_version()
    info["threads"] = args.threads
    try:
        info["loadavg_start"] = open("/proc/loadavg").read().split()[:3]
    except OSError:
        pass
    try:
        rev = subprocess.run(["git", "-C", args.repo, "rev-parse", "--short", "HEAD"],
                             capture_output=True, text=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", args.repo, "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True).stdout.strip()
        info["legible_rev"] = (rev or "no commit") + ("+dirty" if dirty else "")
    except OSError:
        pass
    m = TRACT_VERSION_RE.search(open(os.path.join(PEERS, "tract_runner.Cargo.toml")).read())
    info["tract_version"] = m.group(1) if m else "?"
    try:
        import onnxruntime  # noqa: F401  (present in the scratch venv)
        info["onnxruntime_version"] = onnxruntime.__version__
    except Exception:
        pass
    return info


# --------------------------------------------------------------------------- running

def gnu_time():
    """/usr/bin/time if it is GNU time (has -f/-o), else None."""
    t = "/usr/bin/time"
    if not os.path.exists(t):
        return None
    try:
        ok = subprocess.run([t, "-f", "%M", "-o", os.devnull, "true"], capture_output=True).returncode == 0
    except OSError:
        ok = False
    return t if ok else None


def vm_hwm_kib(pid):
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return None


def run_process(cmd, env, timeout_s, scratch):
    """Run cmd, return (rc, stdout, stderr, peak_rss_kib, rss_method, wall_s).

    The peak RSS is the runner's own: ru_maxrss as reported by GNU time (which
    wait4()s on the runner), or else VmHWM from /proc/PID/status polled every
    10 ms. (ru_maxrss of a child forked straight from this Python process would
    also count this process's pages, inherited across fork+exec.)"""
    timer_bin = gnu_time()
    rss_file = None
    full = list(cmd)
    if timer_bin:
        os.makedirs(scratch, exist_ok=True)
        rss_file = os.path.join(scratch, f".rss-{os.getpid()}")
        full = [timer_bin, "-f", "%M", "-o", rss_file] + full
    t0 = time.monotonic()
    p = subprocess.Popen(full, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
                         stdin=subprocess.DEVNULL, start_new_session=True)
    out, err, hwm = [], [], [0]
    readers = [threading.Thread(target=lambda s, b: b.append(s.read()), args=(p.stdout, out)),
               threading.Thread(target=lambda s, b: b.append(s.read()), args=(p.stderr, err))]
    for t in readers:
        t.start()
    done = threading.Event()

    def poll():
        while not done.wait(0.01):
            v = vm_hwm_kib(p.pid)
            if v:
                hwm[0] = max(hwm[0], v)

    poller = None
    if not timer_bin:
        poller = threading.Thread(target=poll, daemon=True)
        poller.start()
    try:
        p.wait(timeout=timeout_s)
        timed_out = False
    except subprocess.TimeoutExpired:
        timed_out = True
        try:
            os.killpg(p.pid, 9)
        except OSError:
            pass
        p.wait()
    done.set()
    if poller:
        poller.join()
    for t in readers:
        t.join()
    p.stdout.close()
    p.stderr.close()
    stdout = (out[0] if out else b"").decode(errors="replace")
    stderr = (err[0] if err else b"").decode(errors="replace")
    rss, method = None, None
    if timer_bin:
        method = "ru_maxrss (GNU time)"
        try:
            lines = [l for l in open(rss_file).read().splitlines() if l.strip()]
            rss = int(lines[-1])
        except (OSError, ValueError, IndexError):
            pass
        try:
            os.remove(rss_file)
        except OSError:
            pass
    else:
        method = "VmHWM (/proc, polled)"
        rss = hwm[0] or None
    if timed_out:
        stderr = f"error: timed out after {timeout_s:.0f} s\n" + stderr
    return p.returncode, stdout, stderr, rss, method, time.monotonic() - t0


def first_error_line(stderr, rc):
    lines = [l.strip() for l in stderr.splitlines() if l.strip()]
    for l in lines:
        if l.lower().startswith("error"):
            return re.sub(r"^error:?\s*", "", l, flags=re.I)
    for l in lines:
        if "Error" in l or "error" in l:
            return l
    if lines:
        return lines[-1]
    return f"exit code {rc}" if rc else "no output"


def parse_records(stdout, engine):
    recs = []
    for line in stdout.splitlines():
        line = line.strip()
        if not line.startswith("{"):
            continue
        try:
            r = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(r, dict) and "batch" in r and "median_us" in r:
            r.setdefault("engine", engine)
            recs.append(r)
    return recs


def build_cases(args):
    cases = []
    paths = [os.path.abspath(m) for m in args.models]
    labels = short_labels(paths)
    for path, label in zip(paths, labels):
        cases.append({"label": label, "kind": "model", "models": [path], "policies": None})
    for i, s in enumerate(args.set):
        models = [os.path.abspath(m) for m in s.split(",") if m.strip()]
        uniq = list(dict.fromkeys(models))
        names = dict(zip(uniq, short_labels(uniq)))
        names = [names[m] for m in models]
        pol = os.path.abspath(args.legible_policies[i]) if i < len(args.legible_policies) else None
        cases.append({"label": f"set[{len(models)}]: " + " + ".join(names), "kind": "set",
                      "models": models, "policies": pol})
    return cases


def short_labels(paths):
    """Shortest unique path suffix for each path, without a .onnx suffix."""
    if not paths:
        return []
    parts = [p.split(os.sep) for p in paths]
    for k in range(1, max(len(x) for x in parts) + 1):
        labels = ["/".join(x[-k:]) for x in parts]
        if len(set(labels)) == len(labels):
            break
    return [re.sub(r"\.onnx$", "", l) for l in labels]


def runner_cmd(engine, case, args, bins):
    common = ["--batch", ",".join(map(str, args.batch)), "--json",
              "--warmup-ms", str(args.warmup_ms), "--threads", str(args.threads)]
    if args.iters > 0:
        common += ["--iters", str(args.iters)]
    if engine == "onnxruntime":
        return [sys.executable, os.path.join(PEERS, "ort_runner.py")] + case["models"] + common, None
    if engine == "tract":
        return [bins["tract"]] + case["models"] + common, None
    if case["kind"] == "set":
        if not case["policies"]:
            return None, "no --legible-policies TOML given for this set"
        if not os.path.exists(case["policies"]):
            return None, f"policies TOML not found: {case['policies']}"
        return [bins["legible"], "bench", "--policies", case["policies"]] + common, None
    return [bins["legible"], "bench", case["models"][0]] + common, None


# The peers whose CPU view --peer-simd avx2 changes (through LD_PRELOAD).
PEERS_MASKABLE = ("onnxruntime", "tract")


def run_all(args, cases, bins, bin_errors):
    env = dict(os.environ)
    t = str(args.threads)
    env.update(RUST_BACKTRACE="0")
    if args.threads > 0:
        # Keep every engine's helper pools at T threads (0: their defaults).
        env.update(OMP_NUM_THREADS=t, MKL_NUM_THREADS=t, OPENBLAS_NUM_THREADS=t, RAYON_NUM_THREADS=t)
    if args.simd:
        env["LEGIBLE_SIMD"] = args.simd
    else:
        env.pop("LEGIBLE_SIMD", None)
    env.pop(REEXEC_ENV, None)
    runs = []
    for case in cases:
        failed = {}
        for rnd in range(args.rounds):
            k = rnd % len(args.engines)
            order = args.engines[k:] + args.engines[:k]  # rotate who goes first
            for engine in order:
                run = {"case": case["label"], "engine": engine, "round": rnd, "records": [],
                       "rc": None, "rss_kib": None, "wall_s": None, "error": None, "cmd": None}
                runs.append(run)
                if engine in bin_errors:
                    run["error"] = bin_errors[engine]
                    continue
                if engine in failed:  # a deterministic failure: do not retry every round
                    run["error"] = failed[engine]
                    continue
                cmd, err = runner_cmd(engine, case, args, bins)
                if err:
                    run["error"] = failed[engine] = err
                    continue
                run["cmd"] = cmd
                log(f"{case['label']}  {engine:<11} round {rnd + 1}/{args.rounds}: "
                    + " ".join(shlex.quote(c) for c in cmd[-12:]))
                run_env = env
                if engine in PEERS_MASKABLE and bins.get("cpuid_shim"):
                    run_env = dict(env, LD_PRELOAD=bins["cpuid_shim"], CPUID_AVX2_VERBOSE="1")
                rc, out, errtxt, rss, method, wall = run_process(cmd, run_env, args.timeout_s, args.scratch)
                if run_env is not env:
                    # The shim says at exit how many CPUID leaf-7 reads it answered with AVX-512 hidden.
                    masked = [int(m) for m in re.findall(r"cpuid_avx2: masked (\d+)", errtxt)]
                    run["peer_cpuid_masked"] = sum(masked)
                    errtxt = "\n".join(l for l in errtxt.splitlines() if not l.startswith("cpuid_avx2: "))
                run.update(rc=rc, rss_kib=rss, rss_method=method, wall_s=round(wall, 2),
                           records=parse_records(out, engine))
                if errtxt.strip():
                    run["stderr_tail"] = errtxt[-2000:]
                got = {r["batch"] for r in run["records"]}
                missing = [b for b in args.batch if b not in got]
                if rc != 0 or missing:
                    msg = first_error_line(errtxt, rc)
                    if rc == 0:
                        msg = f"no result for batch {','.join(map(str, missing))}" + (
                            f" ({msg})" if errtxt.strip() else "")
                    run["error"] = msg
                    if not run["records"]:
                        failed[engine] = msg
                    log(f"    {engine} fails: {msg}")
                else:
                    med = ", ".join(f"{r['batch']}:{r['median_us']:.1f}" for r in run["records"])
                    log(f"    median us {med}; peak RSS "
                        + (f"{rss / 1024:.1f} MiB" if rss else "unknown"))
    return runs


# --------------------------------------------------------------------------- summary

def summarize(args, cases, runs):
    summary = []
    for case in cases:
        for engine in args.engines:
            eruns = [r for r in runs if r["case"] == case["label"] and r["engine"] == engine]
            errors = [r["error"] for r in eruns if r["error"]]
            rss = [r["rss_kib"] for r in eruns if r["rss_kib"] and r["records"]]
            for b in args.batch:
                per_round = []
                for r in eruns:
                    recs = [x for x in r["records"] if x["batch"] == b]
                    if recs:
                        per_round.append(recs[-1])
                entry = {"case": case["label"], "engine": engine, "batch": b, "rounds": len(per_round)}
                if per_round:
                    med = statistics.median(x["median_us"] for x in per_round)
                    shares = [x["cpu_us"] / x["mean_us"] for x in per_round
                              if x.get("cpu_us") is not None and x.get("mean_us")]
                    if shares:
                        entry["cpu_share"] = round(statistics.median(shares), 3)
                        entry["cpu_us"] = statistics.median(x["cpu_us"] for x in per_round
                                                            if x.get("cpu_us") is not None)
                    entry.update(
                        median_us=med,
                        p99_us=statistics.median(x["p99_us"] for x in per_round),
                        rows_per_s=b / (med * 1e-6) if med > 0 else None,
                        round_medians_us=[x["median_us"] for x in per_round])
                else:
                    entry["error"] = errors[0] if errors else "no result"
                entry["peak_rss_mib"] = round(max(rss) / 1024, 1) if rss else None
                summary.append(entry)
    return summary


def fmt_us(v):
    if v is None:
        return "—"
    if v >= 100:
        return f"{v:,.0f}"
    if v >= 10:
        return f"{v:.1f}"
    return f"{v:.2f}"


def md_escape(s, limit=120):
    s = " ".join(str(s).split()).replace("|", "\\|")
    return s if len(s) <= limit else s[:limit - 1] + "…"


def legible_engine(runs):
    """The SIMD level, CPU model and thread count legible reported (its
    `bench --json` records carry them), or Nones."""
    for run in runs:
        for r in run["records"]:
            if run["engine"] == "legible" and r.get("simd"):
                return r.get("simd"), r.get("cpu"), r.get("threads")
    return None, None, None


def threads_label(args, runs):
    if args.threads > 0:
        return str(args.threads)
    _, _, lt = legible_engine(runs)
    return f"each engine's default (legible: {lt if lt else '?'}, onnxruntime: its default)"


def render_md(args, info, cases, summary, runs, engines_skipped, cmdline):
    get = {(s["case"], s["engine"], s["batch"]): s for s in summary}
    simd, cpu_model, _ = legible_engine(runs)
    L = []
    L.append("# legible vs onnxruntime vs tract: CPU latency")
    L.append("")
    L.append(f"**CPU: {cpu_model or info.get('cpu_model')}; legible SIMD level: {simd or '?'}"
             + (f" (forced with LEGIBLE_SIMD={args.simd})" if args.simd else " (detected)")
             + f"; threads: {threads_label(args, runs)}"
             + ("; peers see an AVX2-only CPU (AVX-512, AMX, AVX-VNNI hidden from CPUID by "
                "scripts/peers/cpuid_avx2.c)" if args.peer_simd == "avx2" else "")
             + "**")
    L.append("")
    L.append(f"Generated {datetime.datetime.now().isoformat(timespec='seconds')} by "
             f"`scripts/bench_peers.py`.")
    L.append("")
    L.append(f"- Command: `{cmdline}`")
    cpu = f"{info.get('cpu_model')}; {info.get('physical_cores', '?')} cores / " \
          f"{info.get('logical_cpus')} logical CPUs ({info.get('affinity_cpus', '?')} usable)"
    if info.get("simd"):
        cpu += f"; {info['simd']}"
    L.append(f"- Machine: {cpu}; {info.get('mem_gib', '?')} GiB RAM; {info.get('kernel')}")
    peaks = info.get("fma_peak_gflops")
    if peaks:
        L.append("- FMA peak of one thread, measured (`legible bench --fma-peak`): "
                 + ", ".join(f"{k} {v:.0f} GFLOP/s" for k, v in sorted(peaks.items(), key=lambda kv: -kv[1])))
    la0, la1 = info.get("loadavg_start"), info.get("loadavg_end")
    if la0:
        L.append(f"- Load average (1/5/15 min) at start: {' '.join(la0)}"
                 + (f"; at end: {' '.join(la1)}" if la1 else "")
                 + ("  **(machine was busy: numbers are noisy)**"
                    if float(la0[0]) > 0.5 * (info.get("affinity_cpus") or 1) else ""))
    L.append(f"- Threads per engine: **{threads_label(args, runs)}**; batches {','.join(map(str, args.batch))}; "
             f"{args.rounds} rounds (fresh process each, engine order rotated); warm-up "
             f"{args.warmup_ms} ms; iterations "
             + (str(args.iters) if args.iters else "auto (~1 s per batch size, 20..100000)"))
    vers = [f"onnxruntime {info.get('onnxruntime_version', '?')} (Python API)",
            f"tract-onnx {info.get('tract_version')}",
            f"legible {info.get('legible_rev', '?')}"]
    L.append("- Engines: " + "; ".join(v for v, e in zip(vers, ENGINES) if e in args.engines))
    for e, why in engines_skipped.items():
        L.append(f"- {e}: skipped ({why})")
    L.append("")
    L.append("Latency per call in microseconds: the median over rounds of each round's median "
             "(p99 likewise). For a policy set one call runs every model of the set once.")
    L.append("")
    eng = args.engines
    peers = [e for e in eng if e != "legible"]
    head = ["model", "batch"] + [f"{SHORT[e]} median µs" for e in eng] + [f"{SHORT[e]} p99 µs" for e in eng]
    show_ratio = "legible" in eng and peers
    if show_ratio:
        head.append("legible / best peer")
    L.append("| " + " | ".join(head) + " |")
    L.append("|" + "|".join(["---"] * 2 + ["---:"] * (len(head) - 2)) + "|")
    for case in cases:
        for b in args.batch:
            row = [md_escape(case["label"], 60), str(b)]
            for e in eng:
                s = get[(case["label"], e, b)]
                if "median_us" in s:
                    flag = " ⚠" if s.get("cpu_share") is not None and s["cpu_share"] < CONTENDED else ""
                    row.append(fmt_us(s["median_us"]) + flag)
                else:
                    row.append(f"fails: {md_escape(s['error'])}")
            for e in eng:
                s = get[(case["label"], e, b)]
                row.append(fmt_us(s.get("p99_us")))
            if show_ratio:
                lg = get[(case["label"], "legible", b)].get("median_us")
                best = [(get[(case["label"], p, b)].get("median_us"), p) for p in peers]
                best = [x for x in best if x[0]]
                if lg and best:
                    v, who = min(best)
                    row.append(f"{lg / v:.2f} (vs {SHORT[who]})")
                else:
                    row.append("—")
            L.append("| " + " | ".join(row) + " |")
    L.append("")
    if any(s.get("cpu_share") is not None and s["cpu_share"] < CONTENDED for s in summary):
        L.append(f"⚠: during the timed calls this runner's process got less than {CONTENDED:.0%} of a CPU "
                 "(process CPU time / wall time, median over rounds): the machine was contended and the "
                 "figure may be inflated by time spent descheduled (calls longer than a scheduler slice "
                 "suffer most). The raw cpu/wall shares are in the JSON.")
        L.append("")
    if any(s.get("cpu_us") is not None for s in summary):
        L.append("Process CPU time per call, µs (all threads of the runner, mean over the timed calls, "
                 "median over rounds). It grows much less than wall time when the machine is busy, so "
                 + ("with one thread it is the better figure to compare engines on a shared machine."
                    if args.threads == 1 else
                    "it shows the work done; with several threads it adds up the threads (spin-waiting "
                    "included) and is not a latency."))
        L.append("")
        L.append("| model | batch | " + " | ".join(f"{SHORT[e]} CPU µs" for e in eng) + " |")
        L.append("|---|---|" + "|".join(["---:"] * len(eng)) + "|")
        for case in cases:
            for b in args.batch:
                cells = []
                for e in eng:
                    x = get[(case["label"], e, b)]
                    cells.append(fmt_us(x.get("cpu_us")) if "median_us" in x else "fails")
                L.append(f"| {md_escape(case['label'], 60)} | {b} | " + " | ".join(cells) + " |")
        L.append("")
    methods = sorted({r.get("rss_method") for r in runs if r.get("rss_method")})
    L.append(f"Peak resident memory of the runner process ({', '.join(methods) or 'n/a'}; MiB, max over "
             "rounds and batch sizes). The ORT figure includes the Python interpreter and numpy.")
    L.append("")
    L.append("| model | " + " | ".join(f"{SHORT[e]} peak RSS MiB" for e in eng) + " |")
    L.append("|---|" + "|".join(["---:"] * len(eng)) + "|")
    for case in cases:
        cells = []
        for e in eng:
            s = get[(case["label"], e, args.batch[0])]
            cells.append(f"{s['peak_rss_mib']:.1f}" if s.get("peak_rss_mib") else
                         ("fails" if s.get("error") else "—"))
        L.append(f"| {md_escape(case['label'], 60)} | " + " | ".join(cells) + " |")
    L.append("")
    L.append("Models:")
    L.append("")
    for case in cases:
        L.append(f"- `{case['label']}`: " + ", ".join(f"`{m}`" for m in case["models"])
                 + (f" (legible: `{case['policies']}`)" if case.get("policies") else ""))
    L.append("")
    L.append("How each engine is run: ORT through `InferenceSession.run` from Python "
             "(intra_op_num_threads=T, inter_op_num_threads=1, ORT_ENABLE_ALL, so its figures "
             "include a few µs of Python call overhead per model); tract with one `into_optimized()` plan per "
             "batch size (concrete input shape) and a reused `SimpleState`; legible with "
             "`legible bench`. Inputs are random (float32 U[0,1), integers in {0,1}).")
    L.append("")
    return "\n".join(L)


def render_png(args, cases, summary, path, runs):
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import matplotlib.ticker  # noqa: F401
    except Exception as e:  # pragma: no cover
        log(f"no plot: matplotlib unavailable ({e})")
        return False
    n = len(cases)
    ncols = min(n, 3)
    nrows = (n + ncols - 1) // ncols
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.2 * ncols, 4.0 * nrows), squeeze=False)
    colors = {"onnxruntime": "tab:blue", "tract": "tab:green", "legible": "tab:red"}
    markers = {"onnxruntime": "o", "tract": "s", "legible": "^"}
    for i, case in enumerate(cases):
        ax = axes[i // ncols][i % ncols]
        title = case["label"] if len(case["label"]) < 48 else case["label"][:45] + "…"
        if not any(s["case"] == case["label"] and "median_us" in s for s in summary):
            ax.set_title(title, fontsize=10)
            ax.text(0.5, 0.5, "every engine fails", ha="center", va="center", transform=ax.transAxes)
            ax.set_xticks([])
            ax.set_yticks([])
            continue
        for e in args.engines:
            pts = [s for s in summary if s["case"] == case["label"] and s["engine"] == e and "median_us" in s]
            if not pts:
                ax.plot([], [], color=colors[e], label=f"{SHORT[e]} (fails)")
                continue
            xs = [s["batch"] for s in pts]
            ax.plot(xs, [s["median_us"] for s in pts], marker=markers[e], color=colors[e], label=SHORT[e])
            ax.plot(xs, [s["p99_us"] for s in pts], ls=":", color=colors[e], alpha=0.5)
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xticks(args.batch)
        ax.set_xticklabels([str(b) for b in args.batch])
        fmt = matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}")
        ax.yaxis.set_major_locator(matplotlib.ticker.LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
        ax.yaxis.set_major_formatter(fmt)
        ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel("batch size")
        ax.set_ylabel("latency per call, µs (median; dotted p99)")
        ax.set_title(title, fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    for j in range(n, nrows * ncols):
        axes[j // ncols][j % ncols].axis("off")
    simd, cpu_model, _ = legible_engine(runs)
    fig.suptitle(f"CPU latency vs batch size, threads: {threads_label(args, runs)}; "
                 f"{cpu_model or '?'}, legible SIMD {simd or '?'}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


# --------------------------------------------------------------------------- main

def main(argv):
    args = parse_args(argv)
    if inside(args.scratch, args.repo):
        raise SystemExit(f"--scratch {args.scratch} is inside the repo {args.repo}; pick a folder outside it")
    reexec_in_venv(args, argv)  # returns only when running under <scratch>/venv

    for m in args.models + [x for s in args.set for x in s.split(",") if x.strip()]:
        if not os.path.exists(m):
            raise SystemExit(f"model not found: {m}")
    engines_skipped = {e: "--engines excludes it" for e in ENGINES if e not in args.engines}
    for e, why in engines_skipped.items():
        log(f"{e}: skipped ({why})")

    bins, bin_errors = {}, {}
    if "tract" in args.engines:
        bins["tract"], err = ensure_tract_runner(args)
        if err:
            bin_errors["tract"] = err
            log(f"tract: {err}")
    if "legible" in args.engines:
        bins["legible"], err = ensure_legible(args)
        if err:
            bin_errors["legible"] = err
            log(f"legible: {err}")

    if args.peer_simd == "avx2" and any(e in args.engines for e in PEERS_MASKABLE):
        bins["cpuid_shim"], err = ensure_cpuid_shim(args)
        if err:
            for e in PEERS_MASKABLE:
                bin_errors[e] = err
            log(f"peers: {err}")

    info = machine_info(args)
    info["peer_simd"] = args.peer_simd
    if bins.get("legible"):
        info["fma_peak_gflops"] = fma_peak(bins["legible"])
    cases = build_cases(args)
    t0 = time.time()
    runs = run_all(args, cases, bins, bin_errors)
    try:
        info["loadavg_end"] = open("/proc/loadavg").read().split()[:3]
    except OSError:
        pass
    ort_v = {r.get("ort_version") for run in runs for r in run["records"] if r.get("ort_version")}
    if ort_v:
        info["onnxruntime_version"] = ",".join(sorted(ort_v))
    simd, _, legible_threads = legible_engine(runs)
    info["legible_simd"], info["legible_threads"] = simd, legible_threads
    info["legible_simd_forced"] = args.simd
    summary = summarize(args, cases, runs)
    cmdline = "python3 scripts/bench_peers.py " + " ".join(shlex.quote(a) for a in argv)
    md = render_md(args, info, cases, summary, runs, engines_skipped, cmdline)
    print(md)
    with open(args.out_md, "w") as f:
        f.write(md)
    with open(args.json_out, "w") as f:
        json.dump({"machine": info, "settings": {k: v for k, v in vars(args).items()},
                   "cases": cases, "summary": summary, "runs": runs,
                   "elapsed_s": round(time.time() - t0, 1)}, f, indent=1)
    try:
        plotted = render_png(args, cases, summary, args.out_png, runs)
    except Exception as e:  # a plot problem must not lose the table
        log(f"no plot: {type(e).__name__}: {e}")
        plotted = False
    log(f"wrote {args.out_md}" + (f", {args.out_png}" if plotted else "") + f", {args.json_out} "
        f"({time.time() - t0:.0f} s of benchmarking)")


if __name__ == "__main__":
    main(sys.argv[1:])
