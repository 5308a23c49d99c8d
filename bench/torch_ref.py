"""Reference PyTorch implementation of the Next Forcing model and objective.

It mirrors nf-model tensor for tensor (same parameter names, so it loads a
checkpoint's model.safetensors), and serves two purposes:

  eval   losses of an explicit batch (weights + batch + every random draw,
         see nf_model::explicit): an independent check of `worker eval-loss`
  bench  the training-step throughput of an expert PyTorch version of the
         same architecture and objective (bench/torch_bench.py: GPU-resident
         step, SDPA or flex_attention, torch.compile per block, activation
         checkpointing, bf16, fused AdamW), for BENCHMARKS.md
  sample the standard-mode rollout throughput of an expert PyTorch version of
         our sampler (bench/torch_sample.py: KV cache, torch.compile, CFG)

    python3 bench/torch_ref.py eval  --config run.toml --weights model.safetensors --batch batch.safetensors
    python3 bench/torch_ref.py bench --preset small [--layers N] [--no-mcp] [--batch 2] [--attn sdpa|flex]
        [--compile [none|default|max-autotune-no-cudagraphs]] [--checkpoint] [--precision autocast|bf16-master]
        [--variants all|ATTN:COMPILE[:OPT],...] [--deadline-s S]
    python3 bench/torch_ref.py sample --preset small [--chunks 4] [--steps 25] [--cfg-scale 5] [--actions]
        [--compile none|default|max-autotune-no-cudagraphs|reduce-overhead] [--variants ...] [--json out.json]

The run config is the TOML `worker train --print-config` prints.
"""
import time

_T0 = time.monotonic()  # --deadline-s counts from here, torch's import included

import argparse
import json
import math
import sys
import tomllib

import torch
import torch.nn as nn
import torch.nn.functional as F

# ---------------------------------------------------------------- config

PRESETS = {
    "tiny": dict(dim=64, heads=4, layers=4, ffn_dim=128, latent_channels=4, patch=[1, 2, 2], text_len=4, text_dim=16,
                 action_dim=4, actions_per_frame=2, fusion_layers=[0, 1, 2, 3], depths=3, blocks_per_depth=1),
    "small": dict(dim=1024, heads=16, layers=12, ffn_dim=4096, latent_channels=48, patch=[1, 2, 2], text_len=64,
                  text_dim=1024, action_dim=30, actions_per_frame=16, fusion_layers=[1, 5, 8, 11], depths=3,
                  blocks_per_depth=3),
    "wan5b": dict(dim=3072, heads=24, layers=30, ffn_dim=14336, latent_channels=48, patch=[1, 2, 2], text_len=512,
                  text_dim=4096, action_dim=30, actions_per_frame=16, fusion_layers=[3, 11, 19, 29], depths=3,
                  blocks_per_depth=3),
}


class Cfg:
    def __init__(self, m):
        self.dim, self.heads, self.layers, self.ffn_dim = m["dim"], m["heads"], m["layers"], m["ffn_dim"]
        self.c, self.patch = m["latent_channels"], m["patch"]
        self.text_len, self.text_dim = m["text_len"], m["text_dim"]
        self.action_dim, self.apf = m["action_dim"], m["actions_per_frame"]
        self.freq_dim, self.eps, self.theta = m.get("freq_dim", 256), m.get("eps", 1e-6), m.get("rope_theta", 1e4)
        mcp = m.get("mcp", m)
        self.depths, self.nb = mcp["depths"], mcp["blocks_per_depth"]
        self.fusion = list(mcp["fusion_layers"])
        self.hd = self.dim // self.heads


class Obj:
    def __init__(self, o):
        self.T = o.get("num_train_timesteps", 1000)
        self.sv, self.sa, self.sm = o.get("shift_video", 5.0), o.get("shift_action", 1.0), o.get("shift_mcp", 10.0)
        self.w = o.get("mcp_loss_weights", [0.5, 0.2, 0.1])


def schedule(shift, T):
    s = torch.tensor([1.0 - i / T for i in range(T)], dtype=torch.float64)
    sig = shift * s / (1 + (shift - 1) * s)
    w = torch.exp(-2 * ((1000 * sig - 500) / 1000) ** 2)
    w = w - w.min()
    w = w / w.mean()
    return sig, w


# ---------------------------------------------------------------- ops

def ln(x, eps):
    return F.layer_norm(x.float(), (x.shape[-1],), eps=eps)


def rms(x, w, eps):
    x32 = x.float()
    return (x32 * torch.rsqrt(x32.pow(2).mean(-1, keepdim=True) + eps) * w.float()).to(x.dtype)


def rope(x, cos, sin):  # x (B, L, H, Dh); cos/sin (L, Dh/2)
    B, L, H, D = x.shape
    xp = x.float().reshape(B, L, H, D // 2, 2)
    x0, x1 = xp[..., 0], xp[..., 1]
    c, s = cos[None, :, None, :], sin[None, :, None, :]
    return torch.stack([x0 * c - x1 * s, x0 * s + x1 * c], -1).reshape(B, L, H, D).to(x.dtype)


def split_dims(d):
    q = d // 6
    return [d - 4 * q, 2 * q, 2 * q]


def rope_table(pos, hd, theta, device):  # pos: (L, 3) float64
    parts = split_dims(hd)
    fr = [theta ** (-(2.0 * torch.arange(p // 2, dtype=torch.float64)) / p) for p in parts]
    ang = torch.cat([pos[:, a:a + 1] * fr[a][None] for a in range(3)], 1)
    return ang.cos().float().to(device), ang.sin().float().to(device)


def video_pos(f, h, w, off=0.0):
    ff, ii, jj = torch.meshgrid(torch.arange(f, dtype=torch.float64), torch.arange(h, dtype=torch.float64),
                                torch.arange(w, dtype=torch.float64), indexing="ij")
    return torch.stack([ff.flatten() + off, ii.flatten(), jj.flatten()], 1)


def action_pos(f, a):
    fr = torch.arange(f, dtype=torch.float64)[:, None] + torch.arange(1, a + 1, dtype=torch.float64)[None] / (a + 1)
    fr = fr.flatten()
    return torch.stack([fr, -torch.ones_like(fr), -torch.ones_like(fr)], 1)


def sinusoid(t, dim):  # t (N,) float64
    half = dim // 2
    om = torch.exp(-math.log(1e4) * torch.arange(half, dtype=torch.float64) / half)
    a = t[:, None] * om[None]
    return torch.cat([a.cos(), a.sin()], 1).float()


def block_mask(F_, hw, apf, m, window, device):
    tags = []
    for noisy in (1, 0):
        for f in range(F_):
            tags += [(2 * (f // m), noisy)] * hw
    for noisy in (1, 0):
        for f in range(F_):
            tags += [(2 * (f // m) + 1, noisy)] * apf
    b = torch.tensor([t[0] for t in tags], device=device)
    n = torch.tensor([t[1] for t in tags], device=device).bool()
    bq, bk = b[:, None], b[None, :]
    nq, nk = n[:, None], n[None, :]
    cc = (~nq) & (~nk) & (bk <= bq)
    nc = nq & (~nk) & (bk < bq)
    nn_ = nq & nk & (bk == bq)
    return (cc | nc | nn_) & ((bq - bk).abs() <= window)


# ---------------------------------------------------------------- modules

class RMSNorm(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(d))


class Attention(nn.Module):
    def __init__(self, d, heads, eps):
        super().__init__()
        self.to_q, self.to_k, self.to_v = nn.Linear(d, d), nn.Linear(d, d), nn.Linear(d, d)
        self.to_out = nn.ModuleList([nn.Linear(d, d)])
        self.norm_q, self.norm_k = RMSNorm(d), RMSNorm(d)
        self.heads, self.eps = heads, eps

    def forward(self, x, ctx=None, rope_cs=None, mask=None, flex=None):
        """`mask`: an additive / boolean tensor for SDPA, or, with `flex` (a flex_attention
        function, bench/torch_bench.py), a BlockMask."""
        ctx = x if ctx is None else ctx
        B, L, D = x.shape
        q = rms(self.to_q(x), self.norm_q.weight, self.eps).view(B, L, self.heads, -1)
        k = rms(self.to_k(ctx), self.norm_k.weight, self.eps).view(B, ctx.shape[1], self.heads, -1)
        v = self.to_v(ctx).view(B, ctx.shape[1], self.heads, -1)
        if rope_cs is not None:
            q, k = rope(q, *rope_cs), rope(k, *rope_cs)
        q, k, v = q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2)
        if mask is not None and flex is not None:
            o = flex(q, k, v, block_mask=mask)
        else:
            o = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.to_out[0](o.transpose(1, 2).reshape(B, L, D))


class GeluProj(nn.Module):
    def __init__(self, i, o):
        super().__init__()
        self.proj = nn.Linear(i, o)

    def forward(self, x):
        return F.gelu(self.proj(x), approximate="tanh")


class FeedForward(nn.Module):
    def __init__(self, d, ff):
        super().__init__()
        self.net = nn.ModuleList([GeluProj(d, ff), nn.Identity(), nn.Linear(ff, d)])

    def forward(self, x):
        return self.net[2](self.net[0](x))


class Block(nn.Module):
    def __init__(self, c: Cfg):
        super().__init__()
        d = c.dim
        self.attn1 = Attention(d, c.heads, c.eps)
        if c.text_dim > 0:
            self.attn2 = Attention(d, c.heads, c.eps)
            self.norm2 = nn.LayerNorm(d, eps=c.eps)
        else:
            self.attn2 = None
        self.ffn = FeedForward(d, c.ffn_dim)
        self.scale_shift_table = nn.Parameter(torch.randn(1, 6, d) / d ** 0.5)
        self.eps = c.eps

    def forward(self, x, text, m, rope_cs, mask):
        e = (self.scale_shift_table[None].float() + m.float())  # (B, L, 6, D)
        sh, sc, g, csh, csc, cg = [e[:, :, i] for i in range(6)]
        h = (ln(x, self.eps) * (1 + sc) + sh).to(x.dtype)
        x = (x.float() + self.attn1(h, None, rope_cs, mask).float() * g).to(x.dtype)
        if self.attn2 is not None:
            h = F.layer_norm(x.float(), (x.shape[-1],), self.norm2.weight.float(), self.norm2.bias.float(), self.eps).to(x.dtype)
            x = x + self.attn2(h, text)
        h = (ln(x, self.eps) * (1 + csc) + csh).to(x.dtype)
        return (x.float() + self.ffn(h).float() * cg).to(x.dtype)


class TwoLinear(nn.Module):
    def __init__(self, i, o, act):
        super().__init__()
        self.linear_1, self.linear_2, self.act = nn.Linear(i, o), nn.Linear(o, o), act

    def forward(self, x):
        return self.linear_2(self.act(self.linear_1(x)))


class CondEmb(nn.Module):
    def __init__(self, c: Cfg, text: bool):
        super().__init__()
        self.time_embedder = TwoLinear(c.freq_dim, c.dim, F.silu)
        self.time_proj = nn.Linear(c.dim, 6 * c.dim)
        self.text_embedder = TwoLinear(c.text_dim, c.dim, lambda x: F.gelu(x, approximate="tanh")) if text else None
        self.freq_dim = c.freq_dim

    def time(self, t):  # t (N,) float64 on cpu
        w = self.time_embedder.linear_1.weight
        temb = self.time_embedder(sinusoid(t, self.freq_dim).to(w.device))
        return temb, self.time_proj(F.silu(temb)).view(t.shape[0], 6, -1)


class Model(nn.Module):
    def __init__(self, c: Cfg):
        super().__init__()
        d, pd = c.dim, c.c * c.patch[1] * c.patch[2]
        self.c = c
        self.patch_embedding_mlp = nn.Linear(pd, d)
        self.condition_embedder = CondEmb(c, c.text_dim > 0)
        if c.action_dim > 0:
            self.action_embedder = nn.Linear(c.action_dim, d)
            self.condition_embedder_action = CondEmb(c, False)
            self.action_proj_out = nn.Linear(d, c.action_dim)
        self.blocks = nn.ModuleList([Block(c) for _ in range(c.layers)])
        self.scale_shift_table = nn.Parameter(torch.randn(1, 2, d) / d ** 0.5)
        self.proj_out = nn.Linear(d, pd)
        if c.depths > 0:
            self.mcp_hidden_fuser = nn.Sequential(nn.Linear(len(c.fusion) * d, d), nn.SiLU(), nn.Linear(d, d))
            self.mcp_input_projections = nn.ModuleList([nn.Linear(2 * d, d) for _ in range(c.depths)])
            self.mcp_blocks = nn.ModuleList([nn.ModuleList([Block(c) for _ in range(c.nb)]) for _ in range(c.depths)])

    def head(self, x, temb, proj):
        t = self.scale_shift_table.float()
        h = ln(x, self.c.eps) * (1 + t[:, 1:2] + temb.float()) + t[:, 0:1] + temb.float()
        return proj(h.to(x.dtype))


def patchify(x, ph, pw):
    B, C, F_, H, W = x.shape
    return x.reshape(B, C, F_, H // ph, ph, W // pw, pw).permute(0, 2, 3, 5, 1, 4, 6).reshape(B, F_ * (H // ph) * (W // pw), C * ph * pw)


def unpatchify(x, C, F_, H, W, ph, pw):
    B = x.shape[0]
    return x.reshape(B, F_, H // ph, W // pw, C, ph, pw).permute(0, 4, 1, 2, 5, 3, 6).reshape(B, C, F_, H, W)


def expand(x, pf):  # (B, F, ...) -> (B, F*pf, ...)
    B, F_ = x.shape[:2]
    return x.unsqueeze(2).expand(B, F_, pf, *x.shape[2:]).reshape(B, F_ * pf, *x.shape[2:])


def forward_train(model: Model, obj: Obj, batch, draws, sched):
    c = model.c
    x0 = batch["latents"]
    dev = x0.device
    B, C, F_, H, W = x0.shape
    ph, pw = c.patch[1], c.patch[2]
    gh, gw = H // ph, W // pw
    hw = gh * gw
    apf = c.apf if c.action_dim > 0 else 0
    nv, na = F_ * hw, F_ * apf
    m, window = draws["chunk_size"], draws["window"]
    sv, wv = sched["video"]
    ce = model.condition_embedder

    def noised(x0, ids, noise, sig, video):
        s = sig[ids].float().to(dev).view(B, F_)
        s = s.view(B, 1, F_, 1, 1) if video else s.view(B, F_, 1, 1)
        return (1 - s) * x0 + s * noise, noise - x0

    def stime(emb, t, pf):
        temb, proj = emb.time(t.flatten())
        return expand(temb.view(B, F_, -1), pf), expand(proj.view(B, F_, 6, -1), pf)

    def wts(ids, w, video, valid=None):
        ww = w[ids].float().to(dev).view(B, F_)
        if valid is not None:
            ww = ww * valid.to(dev).float()[None]
        return ww.view(B, 1, F_, 1, 1) if video else ww.view(B, F_, 1, 1)

    xt, vt = noised(x0, draws["video.ids"], draws["video.noise"], sv, True)
    t_noisy = 1000 * sv[draws["video.ids"]]
    if "history.ids" in draws:
        xc, _ = noised(x0, draws["history.ids"], draws["history.noise"], sv, True)
        t_clean = 1000 * sv[draws["history.ids"]]
    else:
        xc, t_clean = x0, torch.zeros(B, F_, dtype=torch.float64)
    temb_nv, m_nv = stime(ce, t_noisy, hw)
    _, m_cv = stime(ce, t_clean, hw)
    emb = model.patch_embedding_mlp
    hidden = [emb(patchify(xt, ph, pw)), emb(patchify(xc, ph, pw))]
    mods = [m_nv, m_cv]
    pos = [video_pos(F_, gh, gw), video_pos(F_, gh, gw)]
    if c.action_dim > 0:
        a0 = batch["actions"]
        sa, wa = sched["action"]
        at, atg = noised(a0, draws["action.ids"], draws["action.noise"], sa, False)
        temb_na, m_na = stime(model.condition_embedder_action, 1000 * sa[draws["action.ids"]], apf)
        _, m_ca = stime(model.condition_embedder_action, torch.zeros(B, F_, dtype=torch.float64), apf)
        hidden += [model.action_embedder(at.reshape(B, na, -1)), model.action_embedder(a0.reshape(B, na, -1))]
        mods += [m_na, m_ca]
        pos += [action_pos(F_, apf), action_pos(F_, apf)]
    x = torch.cat(hidden, 1)
    mods = torch.cat(mods, 1)
    cos, sin = rope_table(torch.cat(pos, 0), c.hd, c.theta, dev)
    mask = block_mask(F_, hw, apf, m, window, dev)
    text = ce.text_embedder(batch["text"]) if c.text_dim > 0 else None
    collected = {}
    h = x
    for i, blk in enumerate(model.blocks):
        h = blk(h, text, mods, (cos, sin), mask)
        if c.depths > 0 and i in c.fusion:
            collected[i] = h
    vp = unpatchify(model.head(h[:, :nv], temb_nv, model.proj_out), C, F_, H, W, ph, pw)
    out = {"video": ((vp.float() - vt.float()) ** 2 * wts(draws["video.ids"], wv, True)).sum() / (B * C * F_ * H * W)}
    if c.action_dim > 0:
        ap = model.head(h[:, 2 * nv:2 * nv + na], temb_na, model.action_proj_out).reshape(atg.shape)
        out["action"] = ((ap.float() - atg.float()) ** 2 * wts(draws["action.ids"], wa, False)).sum() / atg.numel()
    mcp = []
    if c.depths > 0:
        smc, wmc = sched["mcp"]
        fused = model.mcp_hidden_fuser(torch.cat([collected[l][:, :2 * nv] for l in c.fusion], -1))
        h_prev = fused[:, :nv]
        ctx = [fused[:, nv:]] + ([h[:, 2 * nv:2 * nv + 2 * na]] if na > 0 else [])
        m_rest = mods[:, nv:]
        cos_r, sin_r = cos[nv:], sin[nv:]
        for k in range(c.depths):
            shift = (k + 1) * m
            if F_ - shift <= 0:
                mcp += [torch.zeros((), device=dev)] * (c.depths - k)
                break
            src = torch.clamp(torch.arange(F_) + shift, max=F_ - 1).to(dev)
            xk0 = x0.index_select(2, src)
            ids = draws[f"mcp.{k + 1}.ids"]
            xkt, ktg = noised(xk0, ids, draws[f"mcp.{k + 1}.noise"], smc, True)
            temb_k, m_k = stime(ce, 1000 * smc[ids], hw)
            z = model.mcp_input_projections[k](torch.cat([h_prev, emb(patchify(xkt, ph, pw))], -1))
            seq = torch.cat([z] + ctx, 1)
            cf, sf = rope_table(video_pos(F_, gh, gw, float(shift)), c.hd, c.theta, dev)
            rk = (torch.cat([cf, cos_r]), torch.cat([sf, sin_r]))
            mk = torch.cat([m_k, m_rest], 1)
            for blk in model.mcp_blocks[k]:
                seq = blk(seq, text, mk, rk, mask)
            h_prev = seq[:, :nv]
            pred = unpatchify(model.head(h_prev, temb_k, model.proj_out), C, F_, H, W, ph, pw)
            valid = (torch.arange(F_) + shift < F_)
            # the frames with a target, counted in Python: int(valid.sum()) was
            # torch.compile's one graph break (a host read each step)
            cnt = B * max(F_ - shift, 0) * C * H * W
            mcp.append(((pred.float() - ktg.float()) ** 2 * wts(ids, wmc, True, valid)).sum() / cnt)
    return with_total(out, mcp, obj)


def with_total(out, mcp, obj):
    """`out` with the MCP terms and the weighted total (video + action + Σ w_k · mcp_k)."""
    out["mcp"] = mcp
    total = out["video"] + out.get("action", 0.0)
    for l, w in zip(mcp, obj.w):
        total = total + w * l
    out["total"] = total
    return out


def schedules(obj):
    return {"video": schedule(obj.sv, obj.T), "action": schedule(obj.sa, obj.T), "mcp": schedule(obj.sm, obj.T)}


# ---------------------------------------------------------------- commands

def cmd_eval(a):
    from safetensors.torch import load_file
    cfg = tomllib.load(open(a.config, "rb"))
    c, obj = Cfg(cfg["model"]), Obj(cfg.get("objective", {}))
    model = Model(c)
    sd = load_file(a.weights)
    missing, unexpected = model.load_state_dict({k: v for k, v in sd.items()}, strict=False)
    if missing or unexpected:
        sys.exit(f"weights do not match the reference model: missing {missing[:5]}, unexpected {unexpected[:5]}")
    t = load_file(a.batch)
    dt = torch.float32
    batch = {k: t[k].to(dt) for k in ("latents", "text", "actions") if k in t}
    draws = {"chunk_size": int(t["chunk_size"][0]), "window": int(t["window"][0])}
    for k, v in t.items():
        if k.endswith(".ids"):
            draws[k] = v.long()
        elif k.endswith(".noise"):
            draws[k] = v.to(dt)
    with torch.no_grad():
        out = forward_train(model, obj, batch, draws, schedules(obj))
    res = {"video": float(out["video"]), "action": float(out["action"]) if "action" in out else None,
           "mcp": [float(x) for x in out["mcp"]], "total": float(out["total"])}
    print(json.dumps(res, indent=2))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("eval")
    e.add_argument("--config", required=True)
    e.add_argument("--weights", required=True)
    e.add_argument("--batch", required=True)
    b = sub.add_parser("bench", help="training-step throughput (bench/torch_bench.py)")
    b.add_argument("--preset", default="small", choices=PRESETS)
    b.add_argument("--layers", type=int, default=0)
    b.add_argument("--no-mcp", action="store_true")
    b.add_argument("--batch", type=int, default=2)
    b.add_argument("--frames", type=int, default=8)
    b.add_argument("--chunk-size", type=int, default=2)
    b.add_argument("--warmup", type=int, default=3)
    b.add_argument("--steps", type=int, default=10)
    b.add_argument("--phase-steps", type=int, default=None,
                   help="steps synchronised at the phase boundaries after the timed ones (default: --steps)")
    b.add_argument("--attn", default="sdpa", choices=["sdpa", "flex"])
    b.add_argument("--compile", nargs="?", const="default", default="none",
                   choices=["none", "default", "max-autotune-no-cudagraphs"],
                   help="torch.compile mode; --compile alone means default")
    b.add_argument("--compile-scope", default="block", choices=["block", "model"],
                   help="compile each block (one graph shared by all blocks) or the whole forward")
    b.add_argument("--checkpoint", action="store_true", help="activation checkpointing of every block")
    b.add_argument("--checkpoint-every", type=int, default=0, metavar="N",
                   help="checkpoint only every N-th block of each stack (implies --checkpoint)")
    b.add_argument("--precision", default="autocast", choices=["autocast", "bf16-master"])
    b.add_argument("--variants", default="",
                   help="'all' (sdpa/flex x none/default/max-autotune-no-cudagraphs) or a comma list of "
                        "ATTN:COMPILE[:ckpt|ckptN|nockpt|autocast|bf16-master|block|model...]: one JSON line each, "
                        "then one naming the fastest")
    b.add_argument("--deadline-s", type=float, default=0, help="skip the variants that would end past it")
    b.add_argument("--device", default="auto", help="auto: cuda if available, else cpu")
    b.add_argument("--no-sync-check", action="store_true", help="skip the profiled step that counts H2D copies")
    from torch_sample import add_args as sample_args
    sample_args(sub.add_parser("sample", help="standard-mode rollout throughput (bench/torch_sample.py)"))
    a = ap.parse_args()
    if a.cmd == "eval":
        cmd_eval(a)
    elif a.cmd == "sample":
        from torch_sample import cmd_sample
        a.t0 = _T0
        cmd_sample(a)
    else:
        if a.phase_steps is None:
            a.phase_steps = a.steps
        from torch_bench import cmd_bench
        a.t0 = _T0
        cmd_bench(a)


if __name__ == "__main__":
    main()
