# An independent PyTorch reference of gcq's GCQ world model and its default training step:
# the bump codebook (Eq. 4), the backbones (vit, resnet, hybrid), LatentNorm, the quantizer
# (Eqs. 8-10, straight-through) and train.cpp's loss (weighted reconstruction, beta * commitment,
# the frame tie), re-typed from the method and the C++ semantics. It loads a `gcq export` .npz.
# Left out: prediction, planning, the ablations (learnable codes or action scale), the move-
# validity head, and speed (matching is the plain gather form). The two-stage baselines
# (VQ+UNet, VQ+Transformer): their tokenizer step and their dynamics step, vq tokenizers only.
import json
import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


# ------------------------------------------------------------------------------ export file

def load_export(path):
    """(tensors: dict name -> torch.Tensor, config: dict, meta: dict) of a gcq export .npz."""
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    for key in ("config.json", "export.json"):
        if key not in arrays:
            raise ValueError(f"[gcq_reference.load_export] {path}: no member '{key}.npy'; is it a gcq export?")
    config = json.loads(arrays.pop("config.json").tobytes().decode())
    meta = json.loads(arrays.pop("export.json").tobytes().decode())
    if meta.get("format") != "gcq-export-1":
        raise ValueError(f"[gcq_reference.load_export] {path}: export format {meta.get('format')!r}, expected 'gcq-export-1'")
    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()}, config, meta


# ------------------------------------------------------------------------------ codebook

def inhibition_k(cann):
    """k of the CANN: given, or derived from the ratio 32 pi a^2 k / (J^2 rho) (rho = N^2 / (2 pi)^2)."""
    rho = cann["n"] ** 2 / (2 * math.pi) ** 2
    if cann["k"] > 0:
        return cann["k"], rho
    return cann["inhibition"] * cann["J"] ** 2 * rho / (32 * math.pi * cann["a"] ** 2), rho


def bump_codebook(config):
    """The K x D codes (float32) of config's cann/codebook sections: code (i, j) is the Gaussian bump
    centred at lattice site (i, j) / r, neuron (x, y) at angle -pi + 2 pi x / N, wrapped distances."""
    cann, cb = config["cann"], config["codebook"]
    n, r, a = cann["n"], cb["resolution"], cann["a"]
    side = n * r
    if cb["amplitude"] == "peak":
        amp = cb["peak"]
    else:  # Eq. 4's firing-rate amplitude A
        k, rho = inhibition_k(cann)
        ratio = 32 * math.pi * a * a * k / (cann["J"] ** 2 * rho)
        amp = (1 + math.sqrt(max(0.0, 1 - ratio))) / (4 * math.pi * a * a * k * rho)
    neurons = torch.arange(n, dtype=torch.float64) * (2 * math.pi / n) - math.pi
    centres = torch.arange(side, dtype=torch.float64) * (2 * math.pi / side) - math.pi
    d = torch.remainder(neurons[None, :] - centres[:, None] + math.pi, 2 * math.pi) - math.pi  # (side, N), wrapped
    g = torch.exp(-d * d / (2 * a * a))
    codes = amp * g[:, None, :, None] * g[None, :, None, :]  # (side, side, N, N)
    codes = codes.reshape(side * side, n * n).float()
    # Codes of one sub-neuron class (i mod r, j mod r) are exact rolls of each other: one norm per
    # class, so that exact ties in the matching stay exact (as gcq computes them).
    cls = codes.view(n, r, n, r, n * n)[0, :, 0].pow(2).sum(-1)  # (r, r)
    norms = cls.view(1, r, 1, r).expand(n, r, n, r).reshape(side * side).contiguous()
    return codes, norms, side


# ------------------------------------------------------------------------------ transformer

class Attention(nn.Module):
    def __init__(self, width, heads):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)

    def forward(self, x):  # (N, T, W)
        N, T, W = x.shape
        h, dh = self.heads, W // self.heads
        q, k, v = self.qkv(x).view(N, T, 3, h, dh).permute(2, 0, 3, 1, 4)  # each (N, h, T, dh)
        att = torch.softmax(q @ k.transpose(-2, -1) / math.sqrt(dh), dim=-1)
        return self.proj((att @ v).transpose(1, 2).reshape(N, T, W))


class Block(nn.Module):  # pre-LN
    def __init__(self, c):
        super().__init__()
        W = c["width"]
        self.ln1 = nn.LayerNorm(W)
        self.attn = Attention(W, c["heads"])
        self.ln2 = nn.LayerNorm(W)
        self.fc1 = nn.Linear(W, c["mlp_ratio"] * W)
        self.fc2 = nn.Linear(c["mlp_ratio"] * W, W)

    def forward(self, x):
        x = x + self.attn(self.ln1(x))
        return x + self.fc2(F.gelu(self.fc1(self.ln2(x))))


class Transformer(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.blocks = nn.ModuleList([Block(c) for _ in range(c["depth"])])
        self.ln = nn.LayerNorm(c["width"])

    def forward(self, x):
        for b in self.blocks:
            x = b(x)
        return self.ln(x)


class CodeReadout(nn.Module):
    """Tokens (N, P, W) -> codes (N, M, D). M >= P: code p is patch p's token; the M - P others are
    spatial read-outs ('placed': a softmax heat map over patches times a fixed placement (P, D);
    'learned': per-patch scores through (M - P, P, D); 'heat': the scores' softmax over patches through
    (M - P, P, D); 'global': M - P learned queries attend with the patches). M < P: M learned queries
    attend with the patches."""

    def __init__(self, tokens, c):
        super().__init__()
        M, W, D = c["codes"], c["width"], c["code_dim"]
        self.aligned = M >= tokens
        self.placed = c["spatial"] == "placed"
        self.heat = c["spatial"] == "heat"
        self.extra = M - tokens if self.aligned else M
        self.queried = not self.aligned or (c["spatial"] == "global" and self.extra > 0)
        self.pos = nn.Parameter(torch.zeros(1, tokens, W))
        if self.queried:
            self.queries = nn.Parameter(torch.zeros(1, self.extra, W))
        if self.aligned and self.extra > 0 and not self.queried:
            self.spot = nn.Linear(W, self.extra)
            if self.placed:
                self.register_buffer("placement", torch.zeros(tokens, D))
            else:
                self.to_code = nn.Parameter(torch.zeros(self.extra, tokens, D))
        self.transformer = Transformer(c)
        self.head = nn.Linear(W, D)

    def forward(self, tokens):
        N, P, _ = tokens.shape
        if not self.aligned:
            x = self.transformer(torch.cat([tokens + self.pos, self.queries.expand(N, -1, -1)], 1))
            return self.head(x[:, P:])
        if self.queried:  # patch codes and global codes from one pass
            return self.head(self.transformer(torch.cat([tokens + self.pos, self.queries.expand(N, -1, -1)], 1)))
        x = self.transformer(tokens + self.pos)  # (N, P, W)
        codes = self.head(x)  # (N, P, D)
        if self.extra == 0:
            return codes
        if self.placed:
            heat = torch.softmax(self.spot(x), dim=1)  # (N, P, E), each column sums to 1 over patches
            spatial = heat.transpose(1, 2) @ self.placement  # (N, E, D)
        elif self.heat:
            spatial = torch.einsum("npe,epd->ned", torch.softmax(self.spot(x), dim=1), self.to_code)
        else:
            spatial = torch.einsum("npe,epd->ned", self.spot(x), self.to_code)
        return torch.cat([codes, spatial], 1)


class CodeWriteIn(nn.Module):
    """Codes (N, M, D) -> patch tokens (N, P, W), the mirror of CodeReadout ('placed': each patch reads
    the spatial codes at its site's 3 x 3 window, given by the int64 buffer window (P * 9,); 'global':
    each spatial code is one more token)."""

    def __init__(self, tokens, c):
        super().__init__()
        M, W, D = c["codes"], c["width"], c["code_dim"]
        self.aligned = M >= tokens
        self.placed = c["spatial"] == "placed"
        self.patches = tokens
        self.extra = M - tokens if self.aligned else 0
        self.tokened = self.extra > 0 and c["spatial"] == "global"
        self.add_module("in", nn.Linear(D, W))
        self.code_pos = nn.Parameter(torch.zeros(1, tokens if self.aligned and not self.tokened else M, W))
        if not self.aligned:
            self.queries = nn.Parameter(torch.zeros(1, tokens, W))
        if self.extra > 0 and self.placed:
            self.register_buffer("window", torch.zeros(tokens * 9, dtype=torch.int64))
            self.place = nn.Linear(self.extra * 9, W)
        elif self.extra > 0 and not self.tokened:
            self.to_map = nn.Parameter(torch.zeros(self.extra, D, tokens))
            self.place = nn.Linear(self.extra, W)
        self.transformer = Transformer(c)

    def forward(self, z):
        N, M, _ = z.shape
        lin = getattr(self, "in")
        if not self.aligned:
            x = torch.cat([lin(z) + self.code_pos, self.queries.expand(N, -1, -1)], 1)
            return self.transformer(x)[:, M:]
        P, E = self.patches, self.extra
        if self.tokened:
            return self.transformer(lin(z) + self.code_pos)[:, :P]
        x = lin(z[:, :P]) + self.code_pos
        if E > 0 and self.placed:
            local = z[:, P:].index_select(2, self.window)  # (N, E, P * 9)
            x = x + self.place(local.view(N, E, P, 9).permute(0, 2, 1, 3).reshape(N, P, E * 9))
        elif E > 0:
            x = x + self.place(torch.einsum("ned,edp->npe", z[:, P:], self.to_map))
        return self.transformer(x)


# ------------------------------------------------------------------------------ convolutions

class GroupNorm32(nn.GroupNorm):
    """GroupNorm on float32 input, as gcq's: under bf16 autocast convolutions return bfloat16,
    which PyTorch 1.13's group norm refuses beside float32 parameters."""

    def forward(self, x):
        return super().forward(x.float() if x.dtype in (torch.bfloat16, torch.float16) else x)


def group_norm(ch):
    return GroupNorm32(math.gcd(ch, 8), ch)


def conv(cin, cout, k, stride=1):
    return nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2)


class ResBlock(nn.Module):  # pre-activation: skip(x) + conv(silu(gn(conv(silu(gn(x))))))
    def __init__(self, cin, cout, stride):
        super().__init__()
        self.gn1 = group_norm(cin)
        self.conv1 = conv(cin, cout, 3, stride)
        self.gn2 = group_norm(cout)
        self.conv2 = conv(cout, cout, 3)
        self.skip = conv(cin, cout, 1, stride) if cin != cout or stride != 1 else None

    def forward(self, x):
        h = self.conv1(F.silu(self.gn1(x)))
        h = self.conv2(F.silu(self.gn2(h)))
        return (self.skip(x) if self.skip is not None else x) + h


class Upsample2(nn.Module):
    def forward(self, x):
        return F.interpolate(x, scale_factor=2.0, mode="nearest")


def stage_channels(c, stages):
    return [c["base_channels"] << s for s in range(stages)]


def conv_down(c, ch):
    layers, cur = [conv(c["channels"], c["base_channels"], 3)], c["base_channels"]
    for out in ch:
        layers.append(ResBlock(cur, out, 2))
        layers += [ResBlock(out, out, 1) for _ in range(1, c["res_blocks"])]
        cur = out
    return nn.Sequential(*layers, group_norm(cur), nn.SiLU())


def conv_up(c, ch):
    layers, cur = [], ch[-1] if ch else c["base_channels"]
    for s in range(len(ch) - 1, -1, -1):
        out = ch[s - 1] if s > 0 else c["base_channels"]
        layers += [Upsample2(), ResBlock(cur, out, 1)]
        layers += [ResBlock(out, out, 1) for _ in range(1, c["res_blocks"])]
        cur = out
    return nn.Sequential(*layers, group_norm(cur), nn.SiLU(), conv(cur, c["channels"], 3))


def tokens_of(f):  # (N, W, h, w) -> (N, h w, W)
    return f.flatten(2).transpose(1, 2)


def map_of(t, rows, cols):  # (N, h w, W) -> (N, W, h, w)
    return t.transpose(1, 2).reshape(t.shape[0], t.shape[2], rows, cols)


def grid(c, down):
    """The token grid (rows, cols) of frames H x W downsampled by `down` (a patch, or 2^stages);
    exports before non-square frames have no image_width: square."""
    return c["image"] // down, (c.get("image_width") or c["image"]) // down


# ------------------------------------------------------------------------------ backbones

class Encoder(nn.Module):
    """Frames (N, C, H, W) in [0, 1] -> latents (N, M, D); rolled by `shift` pixels first."""

    def __init__(self, c):
        super().__init__()
        self.c = c
        name, (h, w) = c["name"], grid(c, c["patch"])
        if name == "vit":
            self.embed = nn.Conv2d(c["channels"], c["width"], c["patch"], stride=c["patch"])
            self.readout = CodeReadout(h * w, c)
        elif name == "hybrid":
            ch = stage_channels(c, int(round(math.log2(c["patch"]))))
            self.down = conv_down(c, ch)
            self.embed = conv(ch[-1] if ch else c["base_channels"], c["width"], 1)
            self.readout = CodeReadout(h * w, c)
        elif name == "resnet":
            ch = stage_channels(c, c["stages"])
            sh, sw = grid(c, 1 << c["stages"])
            self.down = conv_down(c, ch)
            self.narrow = conv(ch[-1], c["base_channels"], 1)
            self.fc = nn.Linear(c["base_channels"] * sh * sw, c["codes"] * c["code_dim"])
        else:
            raise ValueError(f"[gcq_reference.Encoder] unknown backbone '{name}'")

    def forward(self, x):
        c = self.c
        if c["shift"]:
            x = torch.roll(x, (c["shift"], c["shift"]), (2, 3))
        if c["name"] == "vit":
            return self.readout(tokens_of(self.embed(x)))
        if c["name"] == "hybrid":
            return self.readout(tokens_of(self.embed(self.down(x))))
        return self.fc(self.narrow(self.down(x)).flatten(1)).view(x.shape[0], c["codes"], c["code_dim"])


class Decoder(nn.Module):
    """Codes (N, M, D) -> frames (N, C, H, W) in [0, 1] (sigmoid of logits rolled back by `shift`)."""

    def __init__(self, c):
        super().__init__()
        self.c = c
        name, (h, w) = c["name"], grid(c, c["patch"])
        if name == "vit":
            self.write_in = CodeWriteIn(h * w, c)
            self.head = nn.Linear(c["width"], c["patch"] ** 2 * c["channels"])
        elif name == "hybrid":
            ch = stage_channels(c, int(round(math.log2(c["patch"]))))
            self.write_in = CodeWriteIn(h * w, c)
            self.unembed = nn.Linear(c["width"], ch[-1] if ch else c["base_channels"])
            self.up = conv_up(c, ch)
        elif name == "resnet":
            ch = stage_channels(c, c["stages"])
            sh, sw = grid(c, 1 << c["stages"])
            self.fc = nn.Linear(c["codes"] * c["code_dim"], c["base_channels"] * sh * sw)
            self.widen = conv(c["base_channels"], ch[-1], 1)
            self.up = conv_up(c, ch)
        else:
            raise ValueError(f"[gcq_reference.Decoder] unknown backbone '{name}'")

    def logits(self, z):
        c = self.c
        if c["name"] == "vit":
            y = F.pixel_shuffle(map_of(self.head(self.write_in(z)), *grid(c, c["patch"])), c["patch"])
        elif c["name"] == "hybrid":
            y = self.up(map_of(self.unembed(self.write_in(z)), *grid(c, c["patch"])))
        else:
            y = self.up(self.widen(self.fc(z.flatten(1)).view(z.shape[0], c["base_channels"], *grid(c, 1 << c["stages"]))))
        return torch.roll(y, (-c["shift"], -c["shift"]), (2, 3)) if c["shift"] else y

    def forward(self, z):
        return torch.sigmoid(self.logits(z))


# ------------------------------------------------------------------------------ LatentNorm

class LatentNorm(nn.Module):
    """The first Mn modules of s (N, M, D) normalised per neuron over the batch (training) or with
    running statistics (eval), then given the codebook's per-neuron mean and spread; the rest pass."""

    def __init__(self, modules, dim):
        super().__init__()
        self.register_buffer("running_mean", torch.zeros(modules, dim))
        self.register_buffer("running_var", torch.ones(modules, dim))
        self.register_buffer("code_mean", torch.zeros(dim))
        self.register_buffer("code_std", torch.ones(dim))
        self.momentum = 0.1

    def forward(self, s):
        Mn = self.running_mean.shape[0]
        head, rest = s[:, :Mn], s[:, Mn:]
        if self.training and s.shape[0] > 1:
            mean, var = head.mean(0), head.var(0, unbiased=False)
            with torch.no_grad():
                self.running_mean.mul_(1 - self.momentum).add_(mean.detach(), alpha=self.momentum)
                self.running_var.mul_(1 - self.momentum).add_(var.detach(), alpha=self.momentum)
        else:
            mean, var = self.running_mean, self.running_var
        out = (head - mean) * torch.rsqrt(var + 1e-5) * self.code_std + self.code_mean
        return torch.cat([out, rest], 1) if rest.shape[1] > 0 else out


# ------------------------------------------------------------------------------ quantizer

def cumulative_shifts(actions, displacements, side):
    """actions (B, T-1) int64, displacements (A, M, 2) -> (B, T, M, 2) shifts, frame 0 unshifted, mod side."""
    steps = displacements[actions]  # (B, T-1, M, 2)
    zero = torch.zeros(steps.shape[0], 1, *steps.shape[2:], dtype=steps.dtype)  # frame 0 (T = 1 too)
    return torch.remainder(torch.cat([zero, steps.cumsum(1)], 1), side)


def shifted_index(k, dt, dp, side):
    """Code index of k moved by (dt, dp) lattice steps on the torus."""
    return torch.remainder(k // side + dt, side) * side + torch.remainder(k % side + dp, side)


def match(latents, shifts, codes, norms, side):
    """Eq. 8: base index (B, M) minimising sum_t |s_t - e_{i + D_t}|^2, i.e. maximising
    sum_t <s_t, e_{i + D_t}> - |e|^2 / 2; ties go to the lowest index (torch.argmax's first maximum)."""
    B, T, M, D = latents.shape
    K = codes.shape[0]
    with torch.no_grad():
        c = latents @ codes.t() - 0.5 * norms  # (B, T, M, K)
        base = torch.arange(K)
        score = torch.zeros(B, M, K, dtype=latents.dtype)
        for t in range(T):
            idx = shifted_index(base.view(1, 1, K), shifts[:, t, :, 0:1], shifts[:, t, :, 1:2], side)  # (B, M, K)
            score += c[:, t].gather(2, idx)
        return score.argmax(2)


def base_score(latents, shifts, codes, norms, side, context, b, m, i):
    """Eq. 8's score of base index i for clip b, module m, in float64: sum over the matched frames
    of <s_t, e_{i + D_t}> - |e|^2 / 2. Two summation orders may split a near-tie of these either
    way; tests use it to tell a near-tie from a wrong match."""
    s = latents[b, :, m].double()
    L = context if 0 < context < s.shape[0] else s.shape[0]
    k = shifted_index(torch.tensor(i), shifts[b, :L, m, 0], shifts[b, :L, m, 1], side)  # (L,)
    return float(((s[:L] * codes.double()[k]).sum(1) - 0.5 * norms.double()[k]).sum())


def quantize(latents, shifts, codes, norms, side, context=0):
    """Eqs. 8-10 with the straight-through estimator: (quantized, indices (B, M), codes (B, T, M),
    commitment = mean((s - sg[s_hat])^2)). context > 0 matches the first `context` frames only."""
    T = latents.shape[1]
    L = context if 0 < context < T else T
    indices = match(latents[:, :L], shifts[:, :L], codes, norms, side)
    per_frame = shifted_index(indices[:, None], shifts[..., 0], shifts[..., 1], side)  # (B, T, M)
    values = codes[per_frame]  # (B, T, M, D)
    quantized = latents + (values - latents).detach()
    commitment = (latents - values).pow(2).mean()
    return quantized, indices, per_frame, commitment


# ------------------------------------------------------------------------------ the model

class GcqWorldModel(nn.Module):
    def __init__(self, config, meta, latent_norm_modules):
        super().__init__()
        self.config, self.meta = config, meta
        bb = meta["backbone"]
        self.encoder = Encoder(bb)
        self.decoder = Decoder(bb)
        if latent_norm_modules > 0:
            self.latent_norm = LatentNorm(latent_norm_modules, bb["code_dim"])
        else:
            self.latent_norm = None
        codes, norms, side = bump_codebook(config)
        self.register_buffer("codes", codes, persistent=False)
        self.register_buffer("norms", norms, persistent=False)
        self.side = side
        am = meta["action_map"]
        self.register_buffer("displacements", torch.tensor(am["displacements"], dtype=torch.int64), persistent=False)
        self.moving = torch.tensor([m for m, g in enumerate(am["module_group"]) if g >= 0], dtype=torch.int64)

    def encode(self, frames):  # (B, T, C, H, W) -> (B, T, M, D)
        B, T = frames.shape[:2]
        z = self.encoder(frames.flatten(0, 1))
        if self.latent_norm is not None:
            z = self.latent_norm(z)
        return z.view(B, T, z.shape[1], z.shape[2])

    def forward(self, frames, actions, context=0):
        B, T = frames.shape[:2]
        latents = self.encode(frames)
        shifts = cumulative_shifts(actions, self.displacements, self.side)
        quantized, indices, per_frame, commitment = quantize(latents, shifts, self.codes, self.norms, self.side, context)
        x = self.decoder(quantized.flatten(0, 1))
        return {"frames": x.view(B, T, *x.shape[1:]), "latents": latents, "quantized": quantized,
                "indices": indices, "codes": per_frame, "commitment": commitment}


def load_model(path):
    """The GCQ world model of a `gcq export` .npz, its weights loaded (strict: every name must match)."""
    tensors, config, meta = load_export(path)
    if meta.get("kind") != "gcq":
        raise ValueError(f"[gcq_reference.load_model] {path}: a '{meta.get('kind')}' model; the reference covers GCQ only")
    if config["model"]["codes"] != "fixed" or config["model"]["action_scale"] != "fixed":
        raise ValueError(f"[gcq_reference.load_model] {path}: the ablations (learnable codes or action scale) are left out")
    if any(k.startswith("validity.") for k in tensors):
        raise ValueError(f"[gcq_reference.load_model] {path}: a model with its own validity head is left out")
    ln = tensors["latent_norm.running_mean"].shape[0] if "latent_norm.running_mean" in tensors else 0
    model = GcqWorldModel(config, meta, ln)
    model.load_state_dict(tensors, strict=True)
    return model


# ------------------------------------------------------------------------------ the loss

def rarity_weight(x):
    """(B, T, 1, H, W), mean 1: 1 / sqrt(frequency in the batch) of each pixel's colour bin (4 levels a channel)."""
    q = (x.detach() * 3.999).floor().clamp(0, 3).long()
    bins = q[:, :, 0] * 16 + q[:, :, 1] * 4 + q[:, :, 2]  # (B, T, H, W)
    freq = torch.bincount(bins.flatten(), minlength=64).float() / bins.numel()
    r = freq[bins].rsqrt()
    return (r / r.mean()).unsqueeze(2)


def reconstruction_weights(x, change_weight, rare_weight):
    """(B, T, 1, H, W), mean 1 per clip: 1 + change_weight * mean over channels of |x - clip mean|,
    plus rare_weight * rarity."""
    w = 1.0 + change_weight * (x - x.mean(1, keepdim=True)).abs().mean(2, keepdim=True)
    if rare_weight > 0:
        w = w + rare_weight * rarity_weight(x)
    return w / w.mean((1, 2, 3, 4), keepdim=True)


def frame_tie_loss(model, latents, per_frame):
    """Cross-entropy of each frame's own reading of each moving module (logits -|s_t - e_j|^2 / tau,
    tau a quarter of the squared neighbour distance) against the clip's trajectory code."""
    e = model.codes
    nn_dist = (e[0] - e[1]).pow(2).sum().item()  # code 1 is code 0 moved by one step along phi
    s = latents[:, :, model.moving]  # (B, T, Mv, D)
    target = per_frame[:, :, model.moving].flatten()
    logits = (2 * s @ e.t() - model.norms) * (4.0 / nn_dist)
    return F.cross_entropy(logits.flatten(0, 2), target)


def training_loss(model, x, actions, context):
    """train.cpp's default step: rec + beta * commitment + frame_tie * tie. Returns (loss, parts, output)."""
    tr = model.config["train"]
    out = model(x, actions, context)
    rec = (reconstruction_weights(x, tr["change_weight"], tr["rare_weight"]) * (out["frames"] - x).pow(2)).mean()
    loss = rec + tr["beta"] * out["commitment"]
    parts = {"rec": rec, "commitment": out["commitment"]}
    if tr["frame_tie"] > 0:
        tie = frame_tie_loss(model, out["latents"], out["codes"].detach())
        loss = loss + tr["frame_tie"] * tie
        parts["tie"] = tie
    return loss, parts, out


def train_step(model, optimizer, x, actions, context, grad_clip, precision="fp32"):
    """One optimizer step as train.cpp takes it: zero, backward, clip the gradient norm, Adam.
    precision "bf16": the forward pass and the loss under CPU autocast to bfloat16 (train.precision)."""
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
        loss, parts, out = training_loss(model, x, actions, context)
    optimizer.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    optimizer.step()
    return loss, parts, out


# ------------------------------------------------------------------------------ the two-stage baselines

class VectorQuantizer(nn.Module):
    """VQ-VAE's quantizer within one training step: each latent's nearest code (the first of
    equals), the straight-through output, the commitment, and the codebook loss when the
    codebook is learned by gradient (vq.ema false). Between steps its state moves (EMA
    updates, the k-means start, dead-code restarts): left out, the step reads the exported
    codebook."""

    def __init__(self, K, D, ema, cosine):
        super().__init__()
        self.ema, self.cosine = ema, cosine
        if ema:
            self.register_buffer("embed", torch.zeros(K, D))
        else:
            self.embed = nn.Parameter(torch.zeros(K, D))
        self.register_buffer("cluster_size", torch.zeros(K))
        self.register_buffer("embed_sum", torch.zeros(K, D))
        for name, shape in (("initialized", ()), ("window_counts", (K,)), ("window_steps", ()), ("restarts", ())):
            self.register_buffer(name, torch.zeros(shape, dtype=torch.int64))

    def codebook(self):
        return F.normalize(self.embed, dim=-1) if self.cosine else self.embed

    def forward(self, latents):  # (N, M, D) -> quantized (N, M, D), indices (N, M), commitment, codebook loss or None
        N, M, D = latents.shape
        flat = latents.reshape(-1, D)
        v = F.normalize(flat, dim=-1) if self.cosine else flat
        book = self.codebook()
        w, b = v.detach(), book.detach()
        index = (w.pow(2).sum(1, keepdim=True) - 2 * w @ b.t() + b.pow(2).sum(1).unsqueeze(0)).argmin(1)
        q = book.index_select(0, index)
        commitment = (v - q.detach()).pow(2).mean()
        codebook_loss = None if self.ema else (v.detach() - q).pow(2).mean()
        return (v + (q - v).detach()).view(N, M, D), index.view(N, M), commitment, codebook_loss


class Tokenizer(nn.Module):
    """A VQ-VAE per frame: the backbone's encoder, the quantizer, its decoder."""

    def __init__(self, backbone, K, vq):
        super().__init__()
        self.encoder = Encoder(backbone)
        self.decoder = Decoder(backbone)
        self.quantizer = VectorQuantizer(K, backbone["code_dim"], vq["ema"], vq["cosine"])

    def forward(self, frames):  # (B, T, C, H, W) -> decoded frames, indices (B, T, M), commitment, codebook loss
        B, T = frames.shape[:2]
        q, index, commitment, codebook_loss = self.quantizer(self.encoder(frames.flatten(0, 1)))
        x = self.decoder(q)
        return x.view(B, T, *x.shape[1:]), index.view(B, T, -1), commitment, codebook_loss

    def encode_indices(self, frames):  # (B, T, M): the encoder and the quantizer, not the decoder
        with torch.no_grad():
            return self.quantizer(self.encoder(frames.flatten(0, 1)))[1].view(frames.shape[0], frames.shape[1], -1)


def tiled(embed, actions, h, w):  # actions (B, t) -> (B t, E, h, w)
    e = embed(actions.reshape(-1))
    return e.view(e.shape[0], e.shape[1], 1, 1).expand(-1, -1, h, w)


class LatentUNet(nn.Module):
    """VQ+UNet's dynamics model: the next latent grid as the current one plus a change, from the
    decoded codes and the action (tiled, concatenated at the input and at the bottleneck); each
    cell's logits are minus its squared distances to the K codes, in units of the codebook's mean
    nearest-neighbour distance^2, times a learned scale."""

    def __init__(self, quantizer, rows, cols, A, C, E):
        super().__init__()
        self.quantizer = [quantizer]  # the tokenizer's (frozen in stage two), not a submodule
        self.rows, self.cols = rows, cols
        D, groups = quantizer.embed.shape[1], 8 if C % 8 == 0 else 4 if C % 4 == 0 else 1
        self.action = nn.Embedding(A, E)
        self.add_module("in", nn.Conv2d(D + E, C, 1))
        self.enc = nn.Conv2d(C, C, 3, padding=1)
        self.down = nn.Conv2d(C, 2 * C, 3, stride=2, padding=1)
        self.mid = nn.Conv2d(2 * C + E, 2 * C, 3, padding=1)
        self.up = nn.Conv2d(3 * C, C, 3, padding=1)
        self.out = nn.Conv2d(C, D, 1)
        self.log_scale = nn.Parameter(torch.tensor(math.log(4.0)))
        self.norm1, self.norm2 = GroupNorm32(groups, C), GroupNorm32(groups, C)
        self.norm3, self.norm4 = GroupNorm32(groups, 2 * C), GroupNorm32(groups, C)

    def forward(self, codes, actions):  # codes (B, t, M), actions (B, t) -> logits (B, t, M, K)
        B, t, M = codes.shape
        rows, cols = self.rows, self.cols
        with torch.no_grad():
            book = self.quantizer[0].codebook()  # (K, D)
            z = book[codes.flatten()].view(B * t, rows, cols, -1).permute(0, 3, 1, 2)
            norms = book.pow(2).sum(-1)
            d2 = (norms.unsqueeze(1) - 2 * book @ book.t() + norms.unsqueeze(0)).clamp_min(0)
            d2.fill_diagonal_(float("inf"))
            unit = d2.min(1).values.clamp_min(1e-12).mean()
        x = F.silu(self.norm1(getattr(self, "in")(torch.cat([z, tiled(self.action, actions, rows, cols)], 1))))
        skip = F.silu(self.norm2(self.enc(x)))
        h = self.down(skip)
        h = F.silu(self.norm3(self.mid(torch.cat([h, tiled(self.action, actions, h.shape[2], h.shape[3])], 1))))
        h = F.interpolate(h, size=(rows, cols), mode="nearest")
        h = F.silu(self.norm4(self.up(torch.cat([h, skip], 1))))
        nxt = (z + self.out(h)).permute(0, 2, 3, 1).reshape(B, t, M, -1)
        dist = (nxt.pow(2).sum(-1, keepdim=True) - 2 * nxt @ book.t() + book.pow(2).sum(-1)).clamp_min(0)
        return -dist / unit * self.log_scale.exp()


def relative_position_index(rows, cols, frames):
    """(N, N), N = frames (M + 1): for query i and key j, the offset (dy, dx) of two code tokens on
    the grid, or query action to key code, code to action, action to action; times two, plus one
    when the key lies in an earlier frame."""
    M, S = rows * cols, rows * cols + 1
    R, out = (2 * rows - 1) * (2 * cols - 1), torch.empty(frames * S, frames * S, dtype=torch.int64)
    for i in range(frames * S):
        for j in range(frames * S):
            si, sj = i % S, j % S
            if si == M or sj == M:
                spatial = R + (0 if sj != M else 1 if si != M else 2)
            else:
                spatial = (si // cols - sj // cols + rows - 1) * (2 * cols - 1) + si % cols - sj % cols + cols - 1
            out[i, j] = 2 * spatial + (1 if i // S > j // S else 0)
    return out


class MaskedBlock(nn.Module):  # pre-LN; relative keys (Shaw et al.) when given
    def __init__(self, W, heads, relatives):
        super().__init__()
        self.heads = heads
        self.norm1, self.norm2 = nn.LayerNorm(W), nn.LayerNorm(W)
        self.qkv, self.proj = nn.Linear(W, 3 * W), nn.Linear(W, W)
        self.fc1, self.fc2 = nn.Linear(W, 2 * W), nn.Linear(2 * W, W)
        if relatives:
            self.relative = nn.Parameter(torch.zeros(relatives, W // heads))

    def forward(self, x, mask, index):
        B, N, W = x.shape
        h, dh = self.heads, W // self.heads
        q, k, v = self.qkv(self.norm1(x)).view(B, N, 3, h, dh).permute(2, 0, 3, 1, 4)
        scores = q @ k.transpose(-1, -2)
        if index is not None:  # q_i . r[index(i, j)], gathered
            scores = scores + (q @ self.relative.t()).gather(-1, index.expand(B, h, N, N))
        att = torch.softmax(scores / math.sqrt(dh) + mask, -1)
        z = x + self.proj((att @ v).transpose(1, 2).reshape(B, N, W))
        return z + self.fc2(F.gelu(self.fc1(self.norm2(z))))


class CodeTransformer(nn.Module):
    """VQ+Transformer's dynamics model: a block-causal Transformer over each frame's code tokens,
    then its action's token; frame t's code positions give frame t + 1's logits."""

    def __init__(self, K, rows, cols, A, W, depth, heads, context, relative):
        super().__init__()
        self.M, self.context, self.relative_positions = rows * cols, context, relative
        self.code, self.action = nn.Embedding(K, W), nn.Embedding(A, W)
        self.slot = nn.Parameter(torch.zeros(self.M + 1, W))
        self.frame = nn.Parameter(torch.zeros(context, W))
        relatives = 2 * ((2 * rows - 1) * (2 * cols - 1) + 3) if relative else 0
        self.index = relative_position_index(rows, cols, context) if relative else None
        self.blocks = nn.ModuleList([MaskedBlock(W, heads, relatives) for _ in range(depth)])
        self.norm = nn.LayerNorm(W)
        self.head = nn.Linear(W, K)

    def forward(self, codes, actions):  # (B, t, M), (B, t) -> (B, t, M, K)
        B, t, M = codes.shape
        C = self.context
        if t > C:  # every output sees at most `context` frames, as in a rollout
            parts = [self.forward(codes[:, :C], actions[:, :C])]
            parts += [self.forward(codes[:, f - C + 1:f + 1], actions[:, f - C + 1:f + 1])[:, -1:] for f in range(C, t)]
            return torch.cat(parts, 1)
        S, W = M + 1, self.slot.shape[1]
        act = self.action(actions).unsqueeze(2)
        code = self.code(codes) + act if self.relative_positions else self.code(codes)
        x = (torch.cat([code, act], 2) + self.slot.view(1, 1, S, W) + self.frame[:t].view(1, t, 1, W)).view(B, t * S, W)
        frame_of = torch.arange(t * S) // S
        mask = torch.where(frame_of.unsqueeze(0) <= frame_of.unsqueeze(1), 0.0, -1e9).to(x.dtype)
        index = self.index[:t * S, :t * S] if self.relative_positions else None
        for block in self.blocks:
            x = block(x, mask, index)
        return self.head(self.norm(x).view(B, t, S, W)[:, :, :M])


class TwoStageModel(nn.Module):
    """VQ+UNet or VQ+Transformer: the tokenizer (stage one) and the dynamics model (stage two)."""

    def __init__(self, config, meta, actions):
        super().__init__()
        self.config, self.meta, self.kind = config, meta, meta["kind"]
        b, (rows, cols) = config["baseline"], meta["grid"]
        K = meta["codebook"]["size"]
        self.tokenizer = Tokenizer(meta["backbone"], K, config["vq"])
        if self.kind == "vq-unet":
            self.dynamics = LatentUNet(self.tokenizer.quantizer, rows, cols, actions, b["channels"], b["action_dim"])
        else:
            self.dynamics = CodeTransformer(K, rows, cols, actions, b["width"], b["depth"], b["heads"], b["context"],
                                            b["positions"] == "relative")

    def dynamics_loss(self, codes, actions):
        """Cross-entropy of each next frame's codes, teacher-forced; a code that changes weighs
        baseline.change_weight, one that stays 1."""
        T = codes.shape[1]
        logits = self.dynamics(codes[:, :T - 1], actions)
        nxt = codes[:, 1:].reshape(-1)
        w = self.config["baseline"]["change_weight"]
        each = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), nxt, reduction="none")
        if w == 1:
            return each.mean()
        weight = 1 + (w - 1) * (nxt != codes[:, :T - 1].reshape(-1)).to(each.dtype)
        return (each * weight).sum() / weight.sum()

    def tokenizer_loss(self, x):
        """Stage one: the squared error weighted as GCQ's, beta * commitment, the codebook loss."""
        tr = self.config["train"]
        frames, index, commitment, codebook_loss = self.tokenizer(x)
        loss = (reconstruction_weights(x, tr["change_weight"], tr["rare_weight"]) * (frames - x).pow(2)).mean()
        loss = loss + tr["beta"] * commitment
        if codebook_loss is not None:
            loss = loss + codebook_loss
        return loss, frames, index


def load_two_stage(path):
    """The two-stage model of a `gcq export` .npz (strict: every name must match)."""
    tensors, config, meta = load_export(path)
    if meta.get("kind") not in ("vq-unet", "vq-transformer"):
        raise ValueError(f"[gcq_reference.load_two_stage] {path}: a '{meta.get('kind')}' model, not a two-stage one")
    if config["baseline"]["quantizer"] != "vq":
        raise ValueError(f"[gcq_reference.load_two_stage] {path}: tokenizer quantizer "
                         f"'{config['baseline']['quantizer']}'; the reference covers vq only")
    model = TwoStageModel(config, meta, tensors["dynamics.action.weight"].shape[0])
    model.load_state_dict(tensors, strict=True)
    return model


def two_stage_step(model, optimizer, x, actions, stage, grad_clip, precision="fp32"):
    """One step of stage 'tokenizer' or 'dynamics' as train.cpp takes it (the other stage's
    parameters stay: their learning rate is 0 there; here the optimizer holds only this stage's)."""
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
        if stage == "tokenizer":
            model.tokenizer.train()
            loss = model.tokenizer_loss(x)[0]
        else:
            model.tokenizer.eval()
            model.dynamics.train()
            loss = model.dynamics_loss(model.tokenizer.encode_indices(x), actions)
    optimizer.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    optimizer.step()
    return loss
