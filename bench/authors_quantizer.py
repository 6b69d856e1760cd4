#!/usr/bin/env python3
"""The GCQ quantizer in the authors' formulation against gcq's, in one invocation.

The formulation of the PyTorch snippet in the paper's rebuttal, re-typed for this benchmark:
latents (B, S, D, H, W) whose H W modules fall into four action groups; for every sample and
group, all K codes' action-shifted trajectories are materialised (B, 4, K, S D) and matched by
one distance matmul against the modules' trajectories (B, 4, N, S D); the nearest trajectory's
codes go out straight through, with the commitment loss. The one change: the snippet rolls a
1-D code index, gcq's codes live on a 2-D torus, so each group's shift here is a 2-D torus
translation (the same index arithmetic as gcq's; the cost is the materialised trajectories and
the matmul either way). Each side runs forward + backward of <q, g> + 0.25 commitment in a fresh
process: time is the median step after warm-up, peak the resident-memory growth of the first
step, work the peak less the outputs both must write (the quantized latents and their gradient).
gcq's side is `bench_quantizer --shape ... --methods auto`. The floor: the bytes the straight-
through interface must move (read the latents and the upstream gradient, write the quantized
latents and the latents' gradient) at the copy bandwidth measured here.

    bench/authors_quantizer.py [--bench build/bench_quantizer] [--threads 1] [--reps 5]
                               [--shape B,S,n,H,W ...]   (D = n^2 neurons, H W modules)
"""
import argparse
import os
import re
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def peak_rss():
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    return -1


def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def authors_step(latents, shifts, codes, side, g):
    """Forward + backward. latents (B, S, D, H, W) requiring grad; shifts (B, S, 4, 2) cumulative
    torus shifts of each group; codes (K, D). Returns the base indices (B, 4, N)."""
    import torch
    import torch.nn.functional as F
    B, S, D, H, W = latents.shape
    K = codes.shape[0]
    N = H * W // 4
    lat = latents.view(B, S, D, 4, N).permute(0, 3, 4, 1, 2).contiguous().view(B, 4, N, S * D)
    k = torch.arange(K).view(1, 1, 1, K)
    dt, dp = shifts[..., 0].permute(0, 2, 1).unsqueeze(-1), shifts[..., 1].permute(0, 2, 1).unsqueeze(-1)  # (B, 4, S, 1)
    rolled = torch.remainder(k // side + dt, side) * side + torch.remainder(k % side + dp, side)  # (B, 4, S, K)
    templates = codes[rolled].permute(0, 1, 3, 2, 4).contiguous().view(B, 4, K, S * D)  # every trajectory
    dist = (lat ** 2).sum(-1, keepdim=True) + (templates ** 2).sum(-1).unsqueeze(-2) - 2 * lat @ templates.transpose(-1, -2)
    index = dist.argmin(-1)  # (B, 4, N)
    picked = torch.gather(templates, 2, index.unsqueeze(-1).expand(-1, -1, -1, S * D))
    commitment = F.mse_loss(picked.detach(), lat)
    q = lat + (picked - lat).detach()
    q = q.view(B, 4, N, S, D).permute(0, 3, 4, 1, 2).contiguous().view(B, S, D, H, W)
    torch.autograd.backward([q, commitment], [g, torch.tensor(0.25)])
    return index


def child(args):
    """One measurement in this fresh process: prints 'ms peak_mb work_mb check'."""
    import torch
    torch.set_num_threads(args.threads)
    sys.path.insert(0, os.path.join(HERE, "..", "python"))
    import gcq_reference as ref
    B, S, n, H, W = args.child
    M, D = H * W, n * n
    torch.manual_seed(0)
    codes, norms, side = ref.bump_codebook({"cann": {"n": n, "a": 0.5}, "codebook": {"resolution": 1, "amplitude": "peak", "peak": 1.0}})
    # Trajectories with noise (as bench_quantizer draws them): one random move of each group a frame.
    moves = torch.tensor([[0, 0], [1, 0], [-1, 0], [0, 1], [0, -1]])
    steps = moves[torch.randint(0, 5, (B, S - 1, 4))]
    shifts = torch.cat([torch.zeros(B, 1, 4, 2, dtype=torch.long), steps.cumsum(1)], 1).remainder(side)  # (B, S, 4, 2)
    base = torch.randint(0, codes.shape[0], (B, 4, M // 4))
    per_frame = ref.shifted_index(base[:, None], shifts[:, :, :, None, 0], shifts[:, :, :, None, 1], side)  # (B, S, 4, N)
    s = codes[per_frame] + 0.3 * torch.randn(B, S, 4, M // 4, D)  # (B, S, 4, N, D)
    latents = s.permute(0, 1, 4, 2, 3).reshape(B, S, D, H, W).contiguous().requires_grad_(True)
    g = torch.randn_like(latents)
    io = 2 * latents.numel() * 4
    before = rss()
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    index = authors_step(latents, shifts, codes, side, g)
    peak = peak_rss() - before
    times = []
    for r in range(args.reps + 1):
        latents.grad = None
        t0 = time.perf_counter()
        authors_step(latents, shifts, codes, side, g)
        if r:  # the first is warm-up
            times.append((time.perf_counter() - t0) * 1000)
    times.sort()
    # The check: Eq. 8 written as the reference's match, on the first sample's first module of
    # each group.
    lat = latents.detach().view(B, S, D, 4, M // 4)[:1, :, :, :, 0].permute(0, 1, 3, 2)  # (1, S, 4, D)
    expect = ref.match(lat, shifts[:1], codes, norms, side)  # (1, 4)
    ok = torch.equal(index[:1, :, 0], expect)
    print(f"{times[len(times) // 2]:.1f} {peak / 2**20:.1f} {max(0, peak - io) / 2**20:.1f} {'ok' if ok else 'DIFFERS'}")


def copy_bandwidth(nbytes, threads):
    """Bytes a second that torch's copy moves (read + write), median of 5."""
    import torch
    torch.set_num_threads(threads)
    a = torch.randn(nbytes // 4)
    b = torch.empty_like(a)
    b.copy_(a)
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        b.copy_(a)
        times.append(time.perf_counter() - t0)
    times.sort()
    return 2 * nbytes / times[2]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bench", default=os.path.join(HERE, "..", "build", "bench_quantizer"))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--shape", action="append", help="B,S,n,H,W (D = n^2, M = H W modules in 4 groups)")
    ap.add_argument("--child", type=lambda t: [int(x) for x in t.split(",")], help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args)
    try:
        import torch  # noqa: F401
    except ImportError as e:
        print(f"authors_quantizer: python3 cannot import torch ({e}); install python3-torch", file=sys.stderr)
        return 2
    if not os.access(args.bench, os.X_OK):
        print(f"authors_quantizer: {args.bench} is not built (scripts/setup.sh builds it)", file=sys.stderr)
        return 2
    # B=32, T=16, 256 modules in 4 groups, N=16; and the default model's training batch (16
    # clips of 8 frames, its 64 static + 4 moving modules, N=16), laid out here as 4 x 17.
    shapes = [tuple(int(x) for x in s.split(",")) for s in (args.shape or ["32,16,16,16,16", "16,8,16,4,17"])]
    print(f"GCQ quantizer forward+backward, {args.threads} threads: the authors' formulation (PyTorch {__import__('torch').__version__}) "
          f"against gcq's auto matcher")
    print(f"{'shape':28} {'side':8} {'ms':>9} {'peak MB':>9} {'work MB':>9}  check")
    for B, S, n, H, W in shapes:
        M = H * W
        if M % 4:
            print(f"authors_quantizer: H W = {M} modules must split into 4 groups", file=sys.stderr)
            return 2
        label = f"B={B} T={S} M={M} N={n} (D=K={n * n})"
        mine = subprocess.run([sys.executable, __file__, "--child", f"{B},{S},{n},{H},{W}", "--threads", str(args.threads),
                               "--reps", str(args.reps)], stdout=subprocess.PIPE, text=True)
        if mine.returncode != 0:
            print(f"{label:28} {'authors':8} failed (exit {mine.returncode}: out of memory?)")
            continue
        a_ms, a_peak, a_work, a_check = mine.stdout.split()
        theirs = subprocess.run([args.bench, "--shape", f"{B},{S},{M},4,{n}", "--methods", "auto", "--reps", str(args.reps),
                                 "--threads", str(args.threads)], stdout=subprocess.PIPE, text=True)
        row = re.search(r"^auto\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s+\S+\s+\S+\s+(\S+)", theirs.stdout, re.M)
        if not row:
            print(f"authors_quantizer: no 'auto' row from {args.bench}:\n{theirs.stdout}", file=sys.stderr)
            return 1
        g_ms, g_peak, g_work, g_check = row.groups()
        floor_bytes = 4 * B * S * M * n * n * 4
        floor_ms = floor_bytes / copy_bandwidth(floor_bytes // 4, args.threads) * 1000
        print(f"{label:28} {'authors':8} {float(a_ms):9.1f} {float(a_peak):9.1f} {float(a_work):9.1f}  {a_check}")
        print(f"{'':28} {'gcq':8} {float(g_ms):9.1f} {float(g_peak):9.1f} {float(g_work):9.1f}  {g_check}")
        print(f"{'':28} {'ratio':8} {float(a_ms) / float(g_ms):8.1f}x {'':9} {float(a_work) / max(float(g_work), 0.1):8.1f}x"
              f"  (gcq faster; less working memory)")
        print(f"{'':28} {'floor':8} {floor_ms:9.1f}  ({floor_bytes / 2**20:.0f} MB through the interface at the measured copy "
              f"bandwidth; gcq at {float(g_ms) / floor_ms:.1f}x the floor)")
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
