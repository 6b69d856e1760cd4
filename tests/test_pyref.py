# The Python reference (python/gcq_reference.py) against the C++ model: runs gcq_pyref_cases,
# loads each case's `gcq export` into the reference and checks its outputs, loss, gradients and
# one Adam step against the C++ ones, at the tolerances in TOL; for the two-stage cases, each
# stage's codes, loss, gradients and gradient norm. Exits 77 (CTest's skip) when
# torch or numpy cannot be imported. Usage: test_pyref.py GCQ_PYREF_CASES WORKDIR [CASE ...].
# Left out: timing (bench/train_step.py).
import copy
import json
import os
import struct
import subprocess
import sys

try:
    import numpy as np
    import torch
except ImportError as e:
    print(f"SKIPPED: python3 cannot import torch/numpy ({e}); install python3-torch python3-numpy")
    sys.exit(77)

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "python"))
import gcq_reference as ref  # noqa: E402

# Relative errors are max |py - c| / max |c| over a tensor; absolute ones max |py - c|.
TOL = {
    "codebook_abs": 1e-7,
    "frames_abs": 1e-5,
    "latents_abs": 1e-4,
    "loss_rel": 1e-5,
    "grad_rel": 1e-4,
    "grad_norm_rel": 1e-5,
    "adam_abs": 1e-5,  # 1% of the default lr
}
# Gradients are judged against the reference run in float64: each tensor's error is max |g - g64|
# over max(max |g64|, 1e-4 of the model's largest gradient entry), so that a gradient that is zero
# in exact arithmetic (a bias ahead of a normalisation: LatentNorm, GroupNorm, the placed codes'
# softmax) is not judged by its rounding noise. C++ passes a tensor when its error is at most
# grad_rel, or at most 4 times the float32 reference's own (tensors where float32 itself is that far
# off: behind LatentNorm the step is ill-conditioned; both float32 implementations then differ
# from float64 by up to 1e-3 relative, and C++ by at most 3.3 times what Python does in the
# cases below). Adam's first step is lr * g / (|g| + eps): rounding noise on a gradient near zero
# becomes +-lr, so the step is compared where |g64| > 1e-6 and exceeds 10 times C++'s error there.


def max_abs(a, b):
    return (a.double() - b.double()).abs().max().item() if a.numel() else 0.0


def max_rel(a, b):
    scale = b.double().abs().max().item()
    return max_abs(a, b) / scale if scale > 0 else max_abs(a, b)


def read_safetensors(path):
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        header = json.loads(f.read(n))
        data = f.read()
    dtypes = {"F32": np.float32, "F64": np.float64, "I64": np.int64, "U8": np.uint8}
    meta = header.pop("__metadata__")
    out = {}
    for name, h in header.items():
        b, e = h["data_offsets"]
        out[name] = torch.from_numpy(np.frombuffer(data[b:e], dtype=dtypes[h["dtype"]]).reshape(h["shape"]).copy())
    return out, meta


def check_match_literal():
    """The reference's matching against Eq. 8 written out: every base code's trajectory, its
    squared distance summed over frames, the first minimum (small random clips, float64)."""
    config = {"cann": {"n": 6, "k": 0, "inhibition": 0.5, "J": 4, "a": 0.5},
              "codebook": {"resolution": 2, "amplitude": "peak", "peak": 1.0}}
    codes, norms, side = ref.bump_codebook(config)
    codes, norms = codes.double(), norms.double()
    g = torch.Generator().manual_seed(0)
    B, T, M, K = 3, 4, 2, codes.shape[0]
    latents = torch.randn(B, T, M, codes.shape[1], generator=g, dtype=torch.float64)
    shifts = torch.randint(0, side, (B, T, M, 2), generator=g)
    got = ref.match(latents, shifts, codes, norms, side)
    for b in range(B):
        for m in range(M):
            cost = [sum(((latents[b, t, m] - codes[ref.shifted_index(torch.tensor(i), shifts[b, t, m, 0], shifts[b, t, m, 1], side)]) ** 2).sum().item()
                        for t in range(T)) for i in range(K)]
            if got[b, m].item() != int(np.argmin(cost)):
                return [f"match: clip {b} module {m}: {got[b, m].item()}, Eq. 8 written out gives {int(np.argmin(cost))}"]
    return []


def tie_note(model, latents, actions, context, mine, theirs):
    """Eq. 8's scores of both choices in float64, for an error message: a relative gap near float32's
    epsilon is a near-tie that the two summation orders split differently."""
    shifts = ref.cumulative_shifts(actions, model.displacements, model.side)
    notes = []
    for b, m in (mine != theirs).nonzero().tolist()[:3]:
        a, o = (ref.base_score(latents, shifts, model.codes, model.norms, model.side, context, b, m, x[b, m].item())
                for x in (mine, theirs))
        notes.append(f"clip {b} module {m}: scores (float64) Python {a:.9g}, C++ {o:.9g}, relative gap {abs(a - o) / abs(o):.1e}")
    return " (" + "; ".join(notes) + ")"


def judge_gradients(worst, failures, prefix, c, model, exact, only=None):
    """Each gradient of `model` (float32, Python) and of the C++ case (c[prefix + "grad." + name])
    against `exact`'s (float64), as described above TOL; `only`: the parameter names' prefix."""
    g64 = {n: p.grad for n, p in exact.named_parameters() if only is None or n.startswith(only)}
    top = max(g.abs().max().item() for g in g64.values() if g is not None)
    for n, p in model.named_parameters():
        if n not in g64:
            continue
        key = prefix + "grad." + n
        if g64[n] is None or key not in c:
            if p.grad is not None and p.grad.abs().max() > 0 or key in c:
                failures.append(f"{n}: a gradient on one side only")
            continue
        scale = max(g64[n].abs().max().item(), 1e-4 * top)
        err_c = (c[key].double() - g64[n]).abs().max().item() / scale
        err_py = (p.grad.double() - g64[n]).abs().max().item() / scale
        worst["grad C++ vs float64"] = max(worst.get("grad C++ vs float64", 0.0), err_c)
        worst["grad Python float32 vs float64"] = max(worst.get("grad Python float32 vs float64", 0.0), err_py)
        worst["grad C++ vs Python"] = max(worst.get("grad C++ vs Python", 0.0),
                                          (c[key].double() - p.grad.double()).abs().max().item() / scale)
        if not (err_c <= TOL["grad_rel"] or err_c <= 4 * err_py):
            failures.append(f"{n}: gradient error {err_c:.3g} against float64 (the float32 reference's: {err_py:.3g})")
    return g64


def check_norm(worst, failures, what, model, exact, theirs):
    """The clipped gradient norm, C++'s against the float64 reference's: within grad_norm_rel, or
    4 times the float32 reference's own error (as the gradients are judged)."""
    norm64 = torch.nn.utils.clip_grad_norm_(exact.parameters(), float("inf")).item()
    err_c = abs(theirs.item() - norm64) / norm64
    err_py = abs(torch.nn.utils.clip_grad_norm_(model.parameters(), float("inf")).item() - norm64) / norm64
    worst[what] = max(worst.get(what, 0.0), err_c)
    if not (err_c <= TOL["grad_norm_rel"] or err_c <= 4 * err_py):
        failures.append(f"{what}: error {err_c:.3g} against float64 (the float32 reference's: {err_py:.3g})")


def vq_ties(model, frames, mine, theirs):
    """Where the two sides' VQ codes differ: (near-ties, a note). A place is a near-tie when the
    float64 reference's squared distances to the two codes differ by under 1e-4 of them (the
    float32 latents of the two sides differ by ~1e-5)."""
    with torch.no_grad():
        z = copy.deepcopy(model.tokenizer.encoder).double()(frames.flatten(0, 1).double())
        book = model.tokenizer.quantizer.codebook().double()
    z = z.view(*mine.shape, -1)
    ties, notes = 0, []
    for where in (mine != theirs).nonzero().tolist():
        v = z[tuple(where)]
        a, b = ((v - book[x[tuple(where)]]).pow(2).sum().item() for x in (mine, theirs))
        gap = abs(a - b) / max(a, b, 1e-30)
        ties += gap < 1e-4
        notes.append(f"at {tuple(where)}: squared distances (float64) Python {a:.9g}, C++ {b:.9g}, relative gap {gap:.1e}")
    return ties, "; ".join(notes[:3])


def check_two_stage_case(case_dir, c, worst, failures, check):
    """A two-stage case: stage two's codes, loss and the dynamics model's gradients, then stage one's
    frames, codes, loss and the tokenizer's gradients (tests/pyref_case.h's write_two_stage_case)."""
    path = os.path.join(case_dir, "export.npz")
    model, exact = ref.load_two_stage(path), ref.load_two_stage(path).double()
    grad_clip = model.config["train"]["grad_clip"]
    x, actions = c["x"], c["actions"]
    for m in (model, exact):
        m.tokenizer.eval()
        m.dynamics.train()
    codes = model.tokenizer.encode_indices(x)
    differ = (codes != c["dyn.codes"]).sum().item()
    if differ:  # near-ties that the two summation orders split differently are reported, not failed
        ties, note = vq_ties(model, x, codes, c["dyn.codes"])
        worst["VQ near-ties split"] = max(worst.get("VQ near-ties split", 0), ties)
        if ties < differ:
            failures.append(f"stage two: the tokenizer's codes differ at {differ} of {codes.numel()} ({note})")
    loss = model.dynamics_loss(c["dyn.codes"], actions)
    check("dynamics loss", max_rel(loss.detach(), c["dyn.loss"]), "loss_rel")
    loss.backward()
    exact.dynamics_loss(c["dyn.codes"], actions).backward()
    judge_gradients(worst, failures, "dyn.", c, model, exact, only="dynamics.")
    check_norm(worst, failures, "dynamics grad_norm", model.dynamics, exact.dynamics, c["dyn.grad_norm"])

    model.zero_grad()
    exact.zero_grad()
    model.tokenizer.train()
    exact.tokenizer.train()
    loss, frames, index = model.tokenizer_loss(x)
    same = (index == c["tok.indices"]).all(-1)  # (B, T): frames whose codes agree
    if not same.all():
        ties, note = vq_ties(model, x, index, c["tok.indices"])
        if ties < (index != c["tok.indices"]).sum().item():
            failures.append(f"stage one: indices differ at {(index != c['tok.indices']).sum().item()} of {index.numel()} ({note})")
    check("tokenizer frames", max_abs(frames[same], c["tok.frames"][same]), "frames_abs")
    if not same.all():  # a split near-tie moves the loss and the gradients by more than rounding
        worst["stage one not judged: a near-tie split"] = 1
        return worst, failures, len(list(model.named_parameters())), sum(p.numel() for p in model.parameters())
    check("tokenizer loss", max_rel(loss.detach(), c["tok.loss"]), "loss_rel")
    loss.backward()
    exact.tokenizer_loss(x.double())[0].backward()
    judge_gradients(worst, failures, "tok.", c, model, exact, only="tokenizer.")
    check_norm(worst, failures, "tokenizer grad_norm", model.tokenizer, exact.tokenizer, c["tok.grad_norm"])
    return worst, failures, len(list(model.named_parameters())), sum(p.numel() for p in model.parameters())


def check_case(case_dir):
    worst, failures = {}, []

    def check(what, value, tol_key):
        worst[what] = max(worst.get(what, 0.0), value)
        if not value <= TOL[tol_key]:
            failures.append(f"{what} = {value:.3g} > {TOL[tol_key]:g} ({tol_key})")

    with np.load(os.path.join(case_dir, "case.npz")) as z:
        c = {k: torch.from_numpy(z[k]) for k in z.files}
    tensors, config, meta = ref.load_export(os.path.join(case_dir, "export.npz"))
    if meta["kind"] != "gcq":
        return check_two_stage_case(case_dir, c, worst, failures, check)
    model = ref.load_model(os.path.join(case_dir, "export.npz"))

    # The two export formats hold the same tensors and config.
    st, st_meta = read_safetensors(os.path.join(case_dir, "export.safetensors"))
    if sorted(st) != sorted(tensors) or any(not torch.equal(st[k], tensors[k]) for k in st):
        failures.append("export.safetensors and export.npz hold different tensors")
    if json.loads(st_meta["config.json"]) != config or json.loads(st_meta["export.json"]) != meta:
        failures.append("export.safetensors and export.npz hold different configs")

    check("codebook", max_abs(model.codes, c["codebook"]), "codebook_abs")
    if model.latent_norm is not None:
        check("code_mean", max_abs(model.codes.mean(0), tensors["latent_norm.code_mean"]), "frames_abs")
        check("code_std", max_abs(model.codes.std(0, unbiased=False), tensors["latent_norm.code_std"]), "frames_abs")

    x, actions, context = c["x"], c["actions"], int(c["context"].item())
    model.eval()
    with torch.no_grad():
        e = model(x, actions, context)
    check("eval.frames", max_abs(e["frames"], c["eval.frames"]), "frames_abs")
    check("eval.latents", max_abs(e["latents"], c["eval.latents"]), "latents_abs")
    if not torch.equal(e["indices"], c["eval.indices"]):
        failures.append(f"eval indices differ at {(e['indices'] != c['eval.indices']).sum().item()} places"
                        + tie_note(model, e["latents"], actions, context, e["indices"], c["eval.indices"]))

    model.train()
    loss, parts, out = ref.training_loss(model, x, actions, context)
    if not torch.equal(out["indices"], c["indices"]):
        failures.append(f"indices differ at {(out['indices'] != c['indices']).sum().item()} of {c['indices'].numel()}"
                        + tie_note(model, out["latents"].detach(), actions, context, out["indices"], c["indices"]))
    if not torch.equal(out["codes"], c["codes"]):
        failures.append("per-frame codes differ")
    check("latents", max_abs(out["latents"], c["latents"]), "latents_abs")
    check("quantized", max_abs(out["quantized"], c["quantized"]), "frames_abs")
    check("frames", max_abs(out["frames"], c["frames"]), "frames_abs")
    check("loss", max_rel(loss.detach(), c["loss"]), "loss_rel")
    for k in ("rec", "commitment", "tie"):
        if k in parts:
            check(k, max_rel(parts[k].detach(), c[k]), "loss_rel")

    model.zero_grad()
    loss.backward()
    names = [n for n, _ in model.named_parameters()]
    exact = ref.load_model(os.path.join(case_dir, "export.npz")).double()
    exact.train()
    loss64, _, out64 = ref.training_loss(exact, x.double(), actions, context)
    exact.zero_grad()
    loss64.backward()
    g64 = judge_gradients(worst, failures, "", c, model, exact)
    norm = torch.nn.utils.clip_grad_norm_(model.parameters(), config["train"]["grad_clip"])
    check("grad_norm", max_rel(norm.detach().double(), c["grad_norm"]), "grad_norm_rel")
    torch.optim.Adam(model.parameters(), lr=config["train"]["lr"]).step()
    for n, p in model.named_parameters():
        if g64[n] is None:
            continue
        g = g64[n].abs()
        mask = (g > 1e-6) & (g > 10 * (c["grad." + n].double() - g64[n]).abs())
        if mask.any():
            check("after Adam", max_abs(p.detach()[mask], c["after." + n][mask]), "adam_abs")
    return worst, failures, len(names), sum(p.numel() for p in model.parameters())


def main():
    if len(sys.argv) < 3:
        print("usage: test_pyref.py GCQ_PYREF_CASES WORKDIR [CASE ...]", file=sys.stderr)
        return 2
    program, work = sys.argv[1], sys.argv[2]
    torch.set_num_threads(1)
    made = subprocess.run([program, work] + sys.argv[3:], stdout=subprocess.PIPE, text=True)
    if made.returncode != 0:
        print(f"test_pyref: error: {program} failed (exit {made.returncode})")
        return 1
    bad = 0
    literal = check_match_literal()
    print("match vs Eq. 8 written out: " + ("equal" if not literal else "; ".join(literal)))
    bad += len(literal)
    for case_dir in made.stdout.split():
        worst, failures, tensors, scalars = check_case(case_dir)
        name = os.path.basename(case_dir)
        figures = ", ".join(f"{k} {v:.2g}" for k, v in worst.items())
        print(f"{name}: {tensors} parameter tensors ({scalars} values), indices "
              f"{'equal' if not any('indices' in f for f in failures) else 'DIFFER'}; {figures}")
        for f in failures:
            print(f"  FAIL {name}: {f}")
        bad += len(failures)
    print("tolerances: " + ", ".join(f"{k} {v:g}" for k, v in TOL.items()))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
