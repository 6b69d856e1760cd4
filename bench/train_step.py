# The side-by-side training-step benchmark, one invocation: for each backbone, bench_train_step
# writes a default-config case (a run, its export, 16 clips x 8 frames of 32 x 32); the Python
# reference (python/gcq_reference.py) is checked against it (loss, indices, gradients), then
# the C++ step and the reference's step are timed at 1 and 2 threads, each in its own process
# (so each peak RSS is its own). Prints one line per case and the ratio C++ / Python, the C++
# step's product rate against the machine's, and each backbone's best-against-best speed-up.
# With --baselines vq-unet,vq-transformer the same for the two-stage models: each one's dynamics
# step (stage two: the frozen tokenizer's codes, then the dynamics loss) and, once, their
# tokenizer's step (stage one; both baselines have the same tokenizer).
# Usage: train_step.py [--bench build/bench_train_step] [--work DIR] [--backbones vit,resnet,hybrid]
#                      [--baselines vq-unet,vq-transformer] [--precision fp32|bf16]
# Left out: GPU runs; absolute times on shared cores are not claims of speed.
import argparse
import json
import os
import subprocess
import sys
import time

def peak_rss_mb():
    """This process's peak RSS (VmHWM: ru_maxrss would carry the parent's peak across fork and exec)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "python"))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))


def python_worker(case_dir, threads, steps, warmup, precision, stage):
    import numpy as np
    import torch
    import gcq_reference as ref

    torch.set_num_threads(threads)
    with np.load(os.path.join(case_dir, "case.npz")) as z:
        x, actions = torch.from_numpy(z["x"]), torch.from_numpy(z["actions"])
        context = int(z["context"]) if "context" in z.files else 0
    if stage:
        model = ref.load_two_stage(os.path.join(case_dir, "export.npz"))
        params = list(getattr(model, stage).parameters())
        step = lambda opt: ref.two_stage_step(model, opt, x, actions, stage, grad_clip, precision)
    else:
        model = ref.load_model(os.path.join(case_dir, "export.npz"))
        model.train()
        params = list(model.parameters())
        step = lambda opt: ref.train_step(model, opt, x, actions, context, grad_clip, precision)[0]
    grad_clip = model.config["train"]["grad_clip"]
    opt = torch.optim.Adam(params, lr=model.config["train"]["lr"])
    rss_before = peak_rss_mb()
    ms, first_loss = [], None
    for s in range(warmup + steps):
        t0 = time.perf_counter()
        value = step(opt).item()
        t = (time.perf_counter() - t0) * 1000
        if s == 0:
            first_loss = value
        if s >= warmup:
            ms.append(t)
    ms_sorted = sorted(ms)
    print(json.dumps({"impl": "python", "threads": threads, "steps": steps, "ms_median": ms_sorted[len(ms) // 2],
                      "ms_mean": sum(ms) / len(ms), "first_loss": first_loss, "rss_before_mb": rss_before,
                      "peak_rss_mb": peak_rss_mb(),
                      "parameters": sum(p.numel() for p in model.parameters())}))


def run_json(cmd, env=None):
    r = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, env=env)
    if r.returncode != 0:
        sys.exit(f"train_step: error: {' '.join(cmd)} failed (exit {r.returncode})")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description="C++ vs the Python reference: the GCQ training step")
    ap.add_argument("--bench", default="build/bench_train_step")
    ap.add_argument("--work", default="out/bench_train_step")
    ap.add_argument("--backbones", default="vit", help="GCQ cases, one a backbone ('' for none)")
    ap.add_argument("--baselines", default="", help="two-stage cases: vq-unet,vq-transformer (default none)")
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--precision", default="fp32", choices=["fp32", "bf16"],
                    help="bf16: both steps' forward passes under CPU autocast to bfloat16 (train.precision bf16)")
    ap.add_argument("--worker", nargs=2, metavar=("CASE_DIR", "THREADS"), help=argparse.SUPPRESS)
    ap.add_argument("--stage", default="", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        return python_worker(args.worker[0], int(args.worker[1]), args.steps, args.warmup, args.precision, args.stage)

    import test_pyref  # the agreement check, at its tolerances

    # (name: also the case's folder, `write` options, the stages timed: "" for GCQ's one step)
    cases = [(b, ["--backbone", b], [""]) for b in args.backbones.split(",") if b]
    for i, m in enumerate(m for m in args.baselines.split(",") if m):
        cases.append((m, ["--model", m], ["dynamics"] + (["tokenizer"] if i == 0 else [])))
    rows = []
    for name, write_options, stages in cases:
        case_dir = os.path.join(args.work, name)
        made = subprocess.run([args.bench, "write", case_dir] + write_options, stdout=subprocess.PIPE, text=True)
        if made.returncode != 0:
            sys.exit(f"train_step: error: {args.bench} write failed (exit {made.returncode})")
        worst, failures, _, scalars = test_pyref.check_case(case_dir)
        agree = "agree" if not failures else "DISAGREE: " + "; ".join(failures)
        print(f"{name}: {scalars} parameters; Python vs C++ on one step: loss rel "
              f"{max(v for k, v in worst.items() if 'loss' in k):.1e}, "
              f"gradients (worst tensor, tests/test_pyref.py's measure) C++ vs float64 "
              f"{worst['grad C++ vs float64']:.1e}, float32 Python vs float64 {worst['grad Python float32 vs float64']:.1e}, "
              f"indices "
              f"{'DIFFER' if any('indices' in f or 'codes' in f for f in failures) else 'equal'}"
              f"{' but for near-ties' if worst.get('VQ near-ties split') else ''} -> {agree}", flush=True)
        for stage in stages:
            backbone = f"{name} {stage}" if stage else name
            for threads in [int(t) for t in args.threads.split(",")]:
                common = ["--steps", str(args.steps), "--warmup", str(args.warmup), "--precision", args.precision]
                c = run_json([args.bench, "time", case_dir, "--threads", str(threads)] + common
                             + (["--stage", stage] if stage else []))
                worker = ([sys.executable, os.path.abspath(__file__), "--worker", case_dir, str(threads)] + common
                          + (["--stage", stage] if stage else []))
                p = run_json(worker)
                # gcq runs OpenBLAS on one thread when LibTorch has several (setup_threads); plain
                # PyTorch leaves OpenBLAS's own pool at one thread a core. The same setting for Python:
                p1 = run_json(worker, dict(os.environ, OPENBLAS_NUM_THREADS="1")) if threads > 1 else None
                rows.append((backbone, threads, c, p, p1))
                extra = (f"; Python with OpenBLAS on 1 thread {p1['ms_median']:.1f} ms/step, C++/that "
                         f"{c['ms_median'] / p1['ms_median']:.2f}" if p1 else "")
                print(f"{backbone} threads {threads}: C++ {c['ms_median']:.1f} ms/step, Python {p['ms_median']:.1f} ms/step, "
                      f"C++/Python time {c['ms_median'] / p['ms_median']:.2f}{extra}; peak RSS C++ {c['peak_rss_mb']:.0f} MB, "
                      f"Python {p['peak_rss_mb']:.0f} MB (first-step loss {c['first_loss']:.6g} / {p['first_loss']:.6g}); "
                      f"C++ products {c['step_gflop']:.1f} GFLOP/step at {c['step_gflops']:.1f} GFLOP/s over the whole step, "
                      f"{100 * c['fraction_of_machine']:.0f}% of the machine's product rate (1024^3: BLAS {c['blas_gflops']:.0f}, "
                      f"oneDNN {c['dnnl_gflops']:.0f} GFLOP/s)",
                      flush=True)
    print("| case | threads | C++ ms/step | Python ms/step | C++/Python time | Python, OpenBLAS 1 thread: ms/step (C++/it) "
          "| C++ peak RSS MB | Python peak RSS MB | C++ GFLOP/s (% of machine) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for b, t, c, p, p1 in rows:
        alt = f"{p1['ms_median']:.1f} ({c['ms_median'] / p1['ms_median']:.2f})" if p1 else "-"
        print(f"| {b} | {t} | {c['ms_median']:.1f} | {p['ms_median']:.1f} | {c['ms_median'] / p['ms_median']:.2f} | {alt} | "
              f"{c['peak_rss_mb']:.0f} | {p['peak_rss_mb']:.0f} | {c['step_gflops']:.0f} ({100 * c['fraction_of_machine']:.0f}%) |")
    # Each side at its best thread setting (for Python, OpenBLAS on one thread is a setting too).
    best = {}
    for b, t, c, p, p1 in rows:
        cb, pb = best.get(b, (None, None))
        cands = [(p, f"{t} threads")] + ([(p1, f"{t} threads, OpenBLAS 1")] if p1 else [])
        if pb is not None:
            cands.append(pb)
        best[b] = (c if cb is None or c['ms_median'] < cb['ms_median'] else cb, min(cands, key=lambda x: x[0]['ms_median']))
    for b, (c, (p, how)) in best.items():
        print(f"{b}: each at its best thread setting, C++ {c['ms_median']:.1f} ms ({c['threads']} threads) against Python "
              f"{p['ms_median']:.1f} ms ({how}): C++ is {p['ms_median'] / c['ms_median']:.2f}x faster")


if __name__ == "__main__":
    main()
