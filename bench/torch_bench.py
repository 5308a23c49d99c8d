"""The training-step benchmark of the reference PyTorch model (`torch_ref.py bench`).

The same architecture and objective as torch_ref.forward_train (which `eval`
uses and this module leaves alone), written as a PyTorch expert would time it:

  * GPU-resident: everything that does not depend on the step's random draws
    (RoPE tables, token tags, the attention mask / BlockMask, the sigma and
    loss-weight tables, the sinusoid of every timestep, MCP frame indices) is
    built once per shape and chunk size before the timed loop (`Static`); the
    step's draws (noise, timestep ids) come from a device torch.Generator. A
    step makes no host-to-device copy and no host sync (checked on CUDA with
    the profiler, `htod_copies_per_step` / `syncs_per_step` in the JSON).
  * modulation per frame: the adaLN shift/scale/gate are (B, frames, 6, D)
    and broadcast over the frame's tokens (video and action segments), never
    materialised per token.
  * attention: `sdpa` (F.scaled_dot_product_attention with the additive mask
    of the boolean block mask, built once) or `flex` (flex_attention with a
    BlockMask that create_block_mask builds from the token tags, compiled);
    cross-attention to text is unmasked SDPA.
  * torch.compile per block (`--compile-scope block`, the default: every
    block of the backbone and the MCP chain shares one compiled graph) or of
    the whole forward (`model`); modes none / default /
    max-autotune-no-cudagraphs.
  * activation checkpointing of every block (`--checkpoint`,
    torch.utils.checkpoint, use_reentrant=False; inside the compiled region
    when compiled per block, as torchtitan does), or of every n-th block of
    each stack (`--checkpoint-every n`, torchtitan's selective layer
    checkpointing; ours: `objective.recompute_every`).
  * precision `autocast` (fp32 parameters, bf16 autocast: the default) or
    `bf16-master` (bf16 parameters under autocast, fp32 master weights and
    gradients in the optimizer); fused AdamW with fp32 state either way.
"""
import gc
import json
import signal
import statistics
import sys
import time
import traceback

import torch
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint as _checkpoint

from torch_ref import PRESETS, Cfg, Obj, Model, ln, rope_table, schedule, sinusoid, video_pos, \
    action_pos, patchify, unpatchify, with_total

COMPILE_MODES = ("none", "default", "max-autotune-no-cudagraphs")
ATTNS = ("sdpa", "flex")
PRECISIONS = ("autocast", "bf16-master")
SCOPES = ("block", "model")


# ---------------------------------------------------------------- static (per shape and chunk size)

def token_tags(F_, hw, apf, m, device):
    """Block id and noisy flag of every token of [noisy video | clean video | noisy action | clean action]."""
    fv = torch.arange(F_, device=device).repeat_interleave(hw)
    fa = torch.arange(F_, device=device).repeat_interleave(apf)
    blk = torch.cat([2 * (fv // m), 2 * (fv // m), 2 * (fa // m) + 1, 2 * (fa // m) + 1])
    noisy = torch.cat([torch.ones_like(fv), torch.zeros_like(fv), torch.ones_like(fa), torch.zeros_like(fa)]).bool()
    return blk, noisy


def allowed(bq, bk, nq, nk, window):
    """The teacher-forcing rule (DESIGN.md §3): clean->clean b_k <= b_q, noisy->clean b_k < b_q,
    noisy->noisy b_k == b_q, clean->noisy never; and |b_q - b_k| <= window."""
    cc = (~nq) & (~nk) & (bk <= bq)
    nc = nq & (~nk) & (bk < bq)
    nn_ = nq & nk & (bk == bq)
    return (cc | nc | nn_) & ((bq - bk).abs() <= window)


class Static:
    """Everything of a step that does not depend on its random draws, on the device."""

    def __init__(self, c: Cfg, obj: Obj, B, F_, H, W, m, window, device, attn, mask_dtype):
        ph, pw = c.patch[1], c.patch[2]
        self.B, self.C, self.F, self.H, self.W, self.m, self.window = B, c.c, F_, H, W, m, window
        self.ph, self.pw, self.gh, self.gw = ph, pw, H // ph, W // pw
        self.hw = self.gh * self.gw
        self.apf = c.apf if c.action_dim > 0 else 0
        self.nv, self.na = F_ * self.hw, F_ * self.apf
        self.L = 2 * (self.nv + self.na)
        self.T, self.attn = obj.T, attn
        f64 = torch.float64
        # sigma, loss weight and the sinusoid of 1000 * sigma of every timestep id, per schedule
        # (the same f64 arithmetic as forward_train, done once: indexing them is bit-identical)
        self.tab = {}
        for name, shift in (("video", obj.sv), ("action", obj.sa), ("mcp", obj.sm)):
            sig, w = schedule(shift, obj.T)
            self.tab[name] = (sig.float().to(device), w.float().to(device), sinusoid(1000 * sig, c.freq_dim).to(device))
        self.sin0 = sinusoid(torch.zeros(1, dtype=f64), c.freq_dim).to(device)  # t = 0 (clean streams)
        pos = [video_pos(F_, self.gh, self.gw)] * 2 + ([action_pos(F_, self.apf)] * 2 if self.apf else [])
        self.cos, self.sin = rope_table(torch.cat(pos, 0), c.hd, c.theta, device)
        self.mcp = []  # per depth: None (no target frame) or (src, valid, cos, sin, count)
        ar = torch.arange(F_)
        for k in range(c.depths):
            shift = (k + 1) * m
            if F_ - shift <= 0:
                self.mcp.append(None)
                continue
            src = torch.clamp(ar + shift, max=F_ - 1).to(device)
            valid = (ar + shift < F_).float().to(device)
            cf, sf = rope_table(video_pos(F_, self.gh, self.gw, float(shift)), c.hd, c.theta, device)
            cnt = B * (F_ - shift) * c.c * H * W
            self.mcp.append((src, valid, torch.cat([cf, self.cos[self.nv:]]), torch.cat([sf, self.sin[self.nv:]]), cnt))
        self.zero = torch.zeros((), device=device)
        blk, noisy = token_tags(F_, self.hw, self.apf, m, device)
        self.tags = (blk, noisy)
        dense = allowed(blk[:, None], blk[None, :], noisy[:, None], noisy[None, :], window)
        self.allowed_pairs = int(dense.sum())  # setup only (FLOP count)
        if attn == "sdpa":
            # additive form of the boolean mask in the compute dtype, as SDPA would convert it on every call
            self.mask = torch.zeros(dense.shape, dtype=mask_dtype, device=device).masked_fill_(~dense, float("-inf"))
        else:
            from torch.nn.attention.flex_attention import create_block_mask

            def mask_mod(b, h, q, k):
                return allowed(blk[q], blk[k], noisy[q], noisy[k], window)

            self.mask = create_block_mask(mask_mod, None, None, self.L, self.L, device=device)
        del dense


# ---------------------------------------------------------------- model pieces (the parameters of torch_ref.Model)

_FLEX = {}


def flex_fn(compiled):
    """flex_attention, wrapped in torch.compile unless it is called from inside a compiled region."""
    from torch.nn.attention.flex_attention import flex_attention
    if not compiled:
        return flex_attention
    if "c" not in _FLEX:
        _FLEX["c"] = torch.compile(flex_attention)
    return _FLEX["c"]


def attention(a, x, ctx, cos, sin, mask, flex):
    """torch_ref.Attention.forward with the mask (additive tensor, BlockMask or None) built once."""
    return a(x, ctx, None if cos is None else (cos, sin), mask, flex or None)


def make_block(st: Static, flex, checkpoint):
    """torch_ref.Block.forward with per-frame modulation: `mf` is (B, frames, 6, D) for the frames
    [noisy video | clean video | noisy action | clean action], broadcast over each frame's tokens.
    `checkpoint`: falsy, none; else the blocks whose `nf_checkpoint` is set (mark_checkpointed: every
    n-th of each stack), and every block where it was never set."""
    fv, nvt, hw, apf = 2 * st.F, 2 * st.nv, st.hw, st.apf

    def seg(fn, xs, es):  # fn over (B, frames, tokens per frame, D) views, per segment
        out = [fn(*[x[:, :nvt].unflatten(1, (fv, hw)) for x in xs], *[e[:, :fv, None] for e in es]).flatten(1, 2)]
        if apf:
            out.append(fn(*[x[:, nvt:].unflatten(1, (fv, apf)) for x in xs], *[e[:, fv:, None] for e in es]).flatten(1, 2))
        return torch.cat(out, 1) if len(out) > 1 else out[0]

    def block(blk, x, text, mf, cos, sin, mask):
        dt, eps = x.dtype, blk.eps
        e = blk.scale_shift_table.float() + mf.float()  # (B, frames, 6, D)
        sh, sc, g, csh, csc, cg = e.unbind(2)
        h = seg(lambda xn, s_, b_: (xn * (1 + s_) + b_).to(dt), [ln(x, eps)], [sc, sh])
        a = attention(blk.attn1, h, None, cos, sin, mask, flex)
        x = seg(lambda x_, a_, g_: (x_.float() + a_.float() * g_).to(dt), [x, a], [g])
        if blk.attn2 is not None:
            h = F.layer_norm(x.float(), (x.shape[-1],), blk.norm2.weight.float(), blk.norm2.bias.float(), eps).to(dt)
            x = x + attention(blk.attn2, h, text, None, None, None, flex)
        h = seg(lambda xn, s_, b_: (xn * (1 + s_) + b_).to(dt), [ln(x, eps)], [csc, csh])
        f = blk.ffn(h)
        return seg(lambda x_, f_, g_: (x_.float() + f_.float() * g_).to(dt), [x, f], [cg])

    if not checkpoint:
        return block
    return lambda blk, *args: (_checkpoint(block, blk, *args, use_reentrant=False, preserve_rng_state=False)
                               if getattr(blk, "nf_checkpoint", True) else block(blk, *args))


def mark_checkpointed(model, every):
    """Blocks 0, n, 2n, ... of the backbone and of each MCP depth are checkpointed (every = n; 0: none),
    as objective.recompute_every picks them."""
    for stack in [model.blocks] + list(getattr(model, "mcp_blocks", [])):
        for i, blk in enumerate(stack):
            blk.nf_checkpoint = every > 0 and i % every == 0


def time_emb(ce, s):  # s: (N, freq_dim) sinusoids -> temb (N, D), proj (N, 6, D); torch_ref.CondEmb.time
    temb = ce.time_embedder(s)
    return temb, ce.time_proj(F.silu(temb)).view(s.shape[0], 6, -1)


def head(model, x, temb, proj, F_, tpf):
    """torch_ref.Model.head with temb per frame: x (B, F*tpf, D), temb (B, F, D)."""
    t = model.scale_shift_table.float()
    te = temb.float()[:, :, None]
    h = ln(x, model.c.eps).unflatten(1, (F_, tpf)) * (1 + t[:, 1:2] + te) + t[:, 0:1] + te
    return proj(h.flatten(1, 2).to(x.dtype))


def forward_fast(model: Model, obj: Obj, st: Static, batch, d, block):
    """torch_ref.forward_train on a Static and device draws d ({video,history,action,mcp.k}.{ids,noise};
    history optional); `block` is make_block's function (possibly compiled / checkpointed)."""
    c = model.c
    x0 = batch["latents"]
    B, C, F_, H, W = x0.shape
    ph, pw, nv, na, hw, apf = st.ph, st.pw, st.nv, st.na, st.hw, st.apf
    sv, wv, sinv = st.tab["video"]
    ce, emb = model.condition_embedder, model.patch_embedding_mlp
    BF = B * F_

    def noised(x0, ids, noise, sig, video):
        s = sig[ids]
        s = s.view(B, 1, F_, 1, 1) if video else s.view(B, F_, 1, 1)
        return (1 - s) * x0 + s * noise, noise - x0

    def wts(ids, w, video, valid=None):
        ww = w[ids]
        if valid is not None:
            ww = ww * valid[None]
        return ww.view(B, 1, F_, 1, 1) if video else ww.view(B, F_, 1, 1)

    depths = [k for k in range(c.depths) if st.mcp[k] is not None]
    smc, wmc, sinm = st.tab["mcp"]
    xt, vt = noised(x0, d["video.ids"], d["video.noise"], sv, True)
    if "history.ids" in d:
        xc, _ = noised(x0, d["history.ids"], d["history.noise"], sv, True)
        s_clean = sinv[d["history.ids"]].view(BF, -1)
    else:
        xc, s_clean = x0, st.sin0.expand(BF, -1)
    # every video stream's time embedding in one call: noisy, clean, then each MCP depth's
    targets, xs = [], [xt, xc]
    sins = [sinv[d["video.ids"]].view(BF, -1), s_clean]
    for k in depths:
        src = st.mcp[k][0]
        xkt, ktg = noised(x0.index_select(2, src), d[f"mcp.{k + 1}.ids"], d[f"mcp.{k + 1}.noise"], smc, True)
        xs.append(xkt)
        targets.append(ktg)
        sins.append(sinm[d[f"mcp.{k + 1}.ids"]].view(BF, -1))
    temb, proj = time_emb(ce, torch.cat(sins))
    temb, proj = temb.view(-1, B, F_, temb.shape[-1]), proj.view(-1, B, F_, 6, proj.shape[-1])
    # every video stream's patch embedding in one call
    pe = emb(patchify(torch.cat(xs), ph, pw)).view(len(xs), B, nv, -1)
    hidden, mods = [pe[0], pe[1]], [proj[0], proj[1]]
    if c.action_dim > 0:
        a0 = batch["actions"]
        sa, wa, sina = st.tab["action"]
        at, atg = noised(a0, d["action.ids"], d["action.noise"], sa, False)
        temb_a, proj_a = time_emb(model.condition_embedder_action,
                                  torch.cat([sina[d["action.ids"]].view(BF, -1), st.sin0.expand(BF, -1)]))
        temb_na = temb_a[:BF].view(B, F_, -1)
        proj_a = proj_a.view(2, B, F_, 6, -1)
        ae = model.action_embedder(torch.cat([at, a0]).reshape(2, B, na, -1))
        hidden += [ae[0], ae[1]]
        mods += [proj_a[0], proj_a[1]]
    x = torch.cat(hidden, 1)
    mf = torch.cat(mods, 1)  # (B, frames, 6, D)
    text = ce.text_embedder(batch["text"]) if c.text_dim > 0 else None
    collected = {}
    h = x
    for i, blk in enumerate(model.blocks):
        h = block(blk, h, text, mf, st.cos, st.sin, st.mask)
        if c.depths > 0 and i in c.fusion:
            collected[i] = h
    vp = unpatchify(head(model, h[:, :nv], temb[0], model.proj_out, F_, hw), C, F_, H, W, ph, pw)
    out = {"video": ((vp.float() - vt.float()) ** 2 * wts(d["video.ids"], wv, True)).sum() / (B * C * F_ * H * W)}
    if c.action_dim > 0:
        ap = head(model, h[:, 2 * nv:2 * nv + na], temb_na, model.action_proj_out, F_, apf).reshape(atg.shape)
        out["action"] = ((ap.float() - atg.float()) ** 2 * wts(d["action.ids"], wa, False)).sum() / atg.numel()
    mcp = []
    if c.depths > 0:
        fused = model.mcp_hidden_fuser(torch.cat([collected[l][:, :2 * nv] for l in c.fusion], -1))
        h_prev = fused[:, :nv]
        ctx = [fused[:, nv:]] + ([h[:, 2 * nv:2 * nv + 2 * na]] if na > 0 else [])
        m_rest = mf[:, F_:]
        for j, k in enumerate(depths):
            _, valid, cos_k, sin_k, cnt = st.mcp[k]
            z = model.mcp_input_projections[k](torch.cat([h_prev, pe[2 + j]], -1))
            seq = torch.cat([z] + ctx, 1)
            mk = torch.cat([proj[2 + j], m_rest], 1)
            for blk in model.mcp_blocks[k]:
                seq = block(blk, seq, text, mk, cos_k, sin_k, st.mask)
            h_prev = seq[:, :nv]
            pred = unpatchify(head(model, h_prev, temb[2 + j], model.proj_out, F_, hw), C, F_, H, W, ph, pw)
            ktg = targets[j]
            mcp.append(((pred.float() - ktg.float()) ** 2 * wts(d[f"mcp.{k + 1}.ids"], wmc, True, valid)).sum() / cnt)
        mcp += [st.zero] * (c.depths - len(depths))  # depths with no target frame (F <= (k+1) M)
    return with_total(out, mcp, obj)


def device_draws(c: Cfg, st: Static, gen, device):
    """A step's random draws, made on the device (two randint and two randn calls)."""
    B, F_, T = st.B, st.F, st.T
    depths = [k for k in range(c.depths) if st.mcp[k] is not None]
    nvid = 2 + len(depths)
    ids = torch.randint(0, T, (nvid, B, F_), device=device, generator=gen)
    hist = torch.randint(500, T, (B, F_), device=device, generator=gen)
    noise = torch.randn(nvid, B, c.c, F_, st.H, st.W, device=device, generator=gen)
    d = {"video.ids": ids[0], "video.noise": noise[0], "history.ids": hist, "history.noise": noise[1]}
    if c.action_dim > 0:
        d["action.ids"] = ids[1]
        d["action.noise"] = torch.randn(B, F_, c.apf, c.action_dim, device=device, generator=gen)
    for j, k in enumerate(depths):
        d[f"mcp.{k + 1}.ids"], d[f"mcp.{k + 1}.noise"] = ids[2 + j], noise[2 + j]
    return d


# ---------------------------------------------------------------- one variant

def model_flops(c: Cfg, st: Static):
    """Matmul + attention FLOPs of a training step (3 x forward; no recompute counted)."""
    B, L, D, nv, na, Tt = st.B, st.L, c.dim, st.nv, st.na, c.text_len
    pd = c.c * c.patch[1] * c.patch[2]
    blk = 2 * B * L * (4 * D * D + 2 * D * c.ffn_dim) + 4 * B * D * st.allowed_pairs
    if c.text_dim > 0:
        blk += 2 * B * L * 2 * D * D + 2 * B * Tt * 2 * D * D + 4 * B * D * L * Tt
    depths = sum(1 for s in st.mcp if s is not None)
    nblocks = c.layers + depths * c.nb
    fwd = nblocks * blk
    fwd += 2 * B * nv * pd * D * (2 + depths) + 2 * B * nv * D * pd * (1 + depths)  # patch embed, proj_out
    if c.text_dim > 0:
        fwd += 2 * B * Tt * (c.text_dim * D + D * D)
    if c.action_dim > 0:
        fwd += 2 * B * 2 * na * c.action_dim * D + 2 * B * na * D * c.action_dim
    if c.depths > 0:
        fwd += 2 * B * 2 * nv * (len(c.fusion) * D * D + D * D) + depths * 2 * B * nv * 2 * D * D
    return 3 * fwd


def master_optimizer(model, lr_kw):
    """bf16 parameters with fp32 master weights and gradients: fused AdamW on the masters."""
    params = [p for p in model.parameters()]
    master = [p.detach().float().clone().requires_grad_(True) for p in params]
    bufs = [torch.zeros_like(m) for m in master]
    opt = torch.optim.AdamW(master, fused=True, **lr_kw)

    @torch.no_grad()
    def step():
        live = [i for i, p in enumerate(params) if p.grad is not None]  # unused ones (MCP depths past F) skip, as in AdamW
        for i, m in enumerate(master):
            m.grad = bufs[i] if params[i].grad is not None else None
        torch._foreach_copy_([bufs[i] for i in live], [params[i].grad for i in live])
        torch.nn.utils.clip_grad_norm_(master, 2.0, foreach=True)
        opt.step()
        torch._foreach_copy_([params[i] for i in live], [master[i] for i in live])
        for p in params:
            p.grad = None
    return step


def run_variant(a, v, device):
    """Build, warm up and time one variant; returns its JSON record."""
    p = dict(PRESETS[a.preset])
    if a.layers:
        p["layers"] = a.layers
        p["fusion_layers"] = [l for l in p["fusion_layers"] if l < a.layers] or [a.layers - 1]
    if a.no_mcp:
        p["depths"] = 0
    c, obj = Cfg(p), Obj({})
    cuda = device.type == "cuda"
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    attn, mode, ckpt, prec, scope = v["attn"], v["compile"], v["checkpoint"], v["precision"], v["scope"]
    torch.manual_seed(0)
    with torch.device(device):
        model = Model(c)
    lr_kw = dict(lr=2e-5, betas=(0.9, 0.95), eps=1e-8, weight_decay=0.1)
    if prec == "bf16-master":
        model.to(torch.bfloat16)
        opt_step = master_optimizer(model, lr_kw)
    else:
        opt = torch.optim.AdamW(model.parameters(), fused=True, **lr_kw)

        def opt_step():
            torch.nn.utils.clip_grad_norm_(model.parameters(), 2.0, foreach=True)
            opt.step()
            opt.zero_grad(set_to_none=True)
    B, F_, H, W = a.batch, a.frames, 24, 20
    g = torch.Generator(device=device)
    g.manual_seed(0)
    batch = {"latents": torch.randn(B, c.c, F_, H, W, device=device, generator=g)}
    if c.text_dim > 0:
        batch["text"] = torch.randn(B, c.text_len, c.text_dim, device=device, generator=g)
    if c.action_dim > 0:
        batch["actions"] = torch.randn(B, F_, c.apf, c.action_dim, device=device, generator=g)
    amp_dtype = torch.bfloat16
    st = Static(c, obj, B, F_, H, W, a.chunk_size, 64, device, attn, amp_dtype)
    compiled = mode != "none"
    kw = {} if mode == "default" else {"mode": mode}
    # flex_attention is compiled on its own in eager variants, inside the compiled region otherwise
    mark_checkpointed(model, ckpt)
    block = make_block(st, flex_fn(not compiled) if attn == "flex" else None, ckpt)
    fwd = forward_fast
    if compiled and scope == "block":
        block = torch.compile(block, **kw)
    elif compiled:
        fwd = torch.compile(forward_fast, **kw)

    def step(marks=None):
        mark = (lambda: (sync(), marks.append(time.perf_counter()))) if marks is not None else (lambda: None)
        mark()
        d = device_draws(c, st, g, device)
        with torch.autocast(device.type, dtype=amp_dtype):
            out = fwd(model, obj, st, batch, d, block)
        mark()
        out["total"].backward()
        mark()
        opt_step()
        mark()

    t0 = time.perf_counter()
    for _ in range(a.warmup):
        step()
    sync()
    warm_s = time.perf_counter() - t0
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    ts = []
    for _ in range(a.steps):
        t0 = time.perf_counter()
        step()
        sync()
        ts.append(time.perf_counter() - t0)
    # phases (forward / backward / clip + optimizer), synchronised at their boundaries
    # in steps of their own after the timed ones, as `worker bench`
    phases = []
    for _ in range(a.phase_steps):
        m = []
        step(m)
        phases.append([m[i + 1] - m[i] for i in range(3)])
    rec = {
        "impl": "torch-compile" if compiled else "torch-eager", "preset": a.preset, "layers": c.layers,
        "mcp": c.depths > 0, "batch": B, "seq_len": st.L, "chunk_size": a.chunk_size,
        "attn": attn, "compile": mode, "compile_scope": scope if compiled else None, "checkpoint": ckpt,
        "precision": prec, "optimizer": "AdamW fused" + (" on fp32 masters" if prec == "bf16-master" else ""),
        "device": torch.cuda.get_device_name() if cuda else "cpu", "torch": torch.__version__,
    }
    med = statistics.median(ts)
    flops = model_flops(c, st)
    rec.update({"median_step_s": med, "tokens_per_s": B * st.L / med,
                "model_tflop_per_step": flops / 1e12, "model_tflops_per_s": flops / med / 1e12})
    if phases:
        rec.update(dict(zip(("median_forward_s", "median_backward_s", "median_optimizer_s"),
                            (statistics.median(p[i] for p in phases) for i in range(3)))))
    rec.update({"params": sum(p.numel() for p in model.parameters()),
                "peak_allocated_gib": torch.cuda.max_memory_allocated() / 2 ** 30 if cuda else None,
                "peak_reserved_gib": torch.cuda.max_memory_reserved() / 2 ** 30 if cuda else None,
                "warmup_s": warm_s, "steps": a.steps, "all_s": ts})
    if cuda and not a.no_sync_check:
        rec.update(sync_check(step))
    return rec


# Kernel classes of a profiled step, first match wins, beside bench/summarize_ncu.py's
# for ours: cuBLAS / cuBLASLt GEMMs, attention (SDPA's flash / efficient kernels,
# flex_attention's Triton templates), the optimizer, Inductor's fused Triton kernels,
# copies, the rest (eager ATen element-wise kernels).
KERNEL_CLASSES = [
    ("GEMM", r"gemm|nvjet|cutlass|xmma|cublas|splitKreduce"),
    ("attention", r"flash|fmha|_tem_fused|^(?!triton_).*attention"),
    ("optimizer", r"multi_tensor_apply|adam|l2norm"),
    ("fused (Triton)", r"^triton_"),
    ("copies", r"(?i)copy|memcpy|memset"),
    ("other", r""),
]


def kernel_table(prof):
    """The step's device kernels from the profile, per class and the longest 15 by name (ms)."""
    import re
    from collections import defaultdict
    from torch.autograd import DeviceType
    by, count, total, n = defaultdict(float), defaultdict(int), defaultdict(float), 0
    for e in prof.events():
        if e.device_type != DeviceType.CUDA:
            continue
        ms = e.time_range.elapsed_us() / 1e3
        klass = next(c for c, pat in KERNEL_CLASSES if re.search(pat, e.name))
        by[klass] += ms
        total[e.name] += ms
        count[e.name] += 1
        n += 1
    top = sorted(total, key=total.get, reverse=True)[:15]
    return {"kernels_per_step": n, "kernel_ms_per_step": sum(by.values()),
            "kernel_ms_by_class": {c: by[c] for c, _ in KERNEL_CLASSES if c in by},
            "kernel_top": [[k[:120], total[k], count[k]] for k in top]}


def sync_check(step):
    """One more step under the profiler: its host-to-device copies and host syncs, and
    where its device time goes (`kernel_table`)."""
    from torch.profiler import ProfilerActivity, profile
    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
        step()
    torch.cuda.synchronize()
    names = [e.name for e in prof.events()]
    htod = sum(1 for n in names if "HtoD" in n)
    syncs = sum(1 for n in names if n in ("cudaStreamSynchronize", "cudaDeviceSynchronize", "cudaMemcpy",
                                          "cudaEventSynchronize"))
    out = {"htod_copies_per_step": htod, "syncs_per_step": syncs}
    try:
        out.update(kernel_table(prof))
    except Exception as e:  # noqa: BLE001: the table is extra; the step's timing stands without it
        out["kernel_table_error"] = f"{type(e).__name__}: {e}"[:300]
    return out


# ---------------------------------------------------------------- commands

def parse_variants(a):
    """--variants: 'all' or a comma list of ATTN:COMPILE[:OPT...] with OPT in ckpt, nockpt,
    autocast, bf16-master, block, model; the flags give what an item leaves out."""
    base = {"attn": a.attn, "compile": a.compile, "checkpoint": a.checkpoint_every or int(a.checkpoint),
            "precision": a.precision,
            "scope": a.compile_scope}
    if not a.variants:
        return [base]
    # 'all': the cheap compiles first, so that a deadline cuts the max-autotune ones
    items = [f"{at}:{cm}" for cm in COMPILE_MODES for at in ATTNS] if a.variants == "all" else a.variants.split(",")
    out = []
    for it in items:
        v = dict(base)
        parts = it.strip().split(":")
        if len(parts) < 2 or parts[0] not in ATTNS or parts[1] not in COMPILE_MODES:
            sys.exit(f"bad variant {it!r}: want ATTN:COMPILE[:OPT...], ATTN in {ATTNS}, COMPILE in {COMPILE_MODES}")
        v["attn"], v["compile"] = parts[0], parts[1]
        for o in parts[2:]:
            if o in ("ckpt", "nockpt"):
                v["checkpoint"] = int(o == "ckpt")
            elif o.startswith("ckpt") and o[4:].isdigit() and int(o[4:]) > 0:
                v["checkpoint"] = int(o[4:])
            elif o in PRECISIONS:
                v["precision"] = o
            elif o in SCOPES:
                v["scope"] = o
            else:
                sys.exit(f"bad option {o!r} in variant {it!r}")
        out.append(v)
    return out


def vname(v):
    s = f"{v['attn']}:{v['compile']}"
    if v["compile"] != "none" and v["scope"] != "block":
        s += ":" + v["scope"]
    if v["checkpoint"]:
        s += ":ckpt" if v["checkpoint"] == 1 else f":ckpt{v['checkpoint']}"
    if v["precision"] != "autocast":
        s += ":" + v["precision"]
    return s


class Deadline(Exception):
    pass


def _alarm(signum, frame):
    raise Deadline("deadline reached")


def cleanup(device):
    gc.collect()
    torch._dynamo.reset()
    _FLEX.clear()
    if device.type == "cuda":
        torch.cuda.empty_cache()


def cmd_bench(a):
    start = getattr(a, "t0", None) or time.monotonic()
    device = torch.device(a.device if a.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu"))
    if device.type == "cuda":
        torch.set_float32_matmul_precision("high")
    variants = parse_variants(a)
    many = bool(a.variants)
    results, took = [], {}
    deadline = a.deadline_s
    if deadline and hasattr(signal, "SIGALRM"):
        signal.signal(signal.SIGALRM, _alarm)
    stop = False
    for v in variants:
        name = vname(v)
        if stop:
            print(json.dumps({"variant": name, "skipped": "deadline"}), flush=True)
            continue
        left = deadline - (time.monotonic() - start) if deadline else None
        est = took.get(v["compile"]) or (max(took.values()) if took else 0)
        if left is not None and (left <= 1 or est > left):
            print(json.dumps({"variant": name, "skipped": f"deadline: {left:.0f} s left, about {est:.0f} s needed"}),
                  flush=True)
            continue
        t0 = time.monotonic()
        try:
            if left is not None and hasattr(signal, "SIGALRM"):
                signal.alarm(max(1, int(left)))
            rec = run_variant(a, v, device)
            rec["variant"] = name
            results.append(rec)
            print(json.dumps(rec), flush=True)
        except Deadline:
            print(json.dumps({"variant": name, "error": "deadline reached mid-variant"}), flush=True)
            stop = True
        except Exception as e:  # noqa: BLE001: one variant's failure (OOM, compile error) is a line, not the end
            msg = f"{type(e).__name__}: {e}"
            print(json.dumps({"variant": name, "error": msg[:2000]}), flush=True)
            traceback.print_exc(file=sys.stderr)
            if not many:
                sys.exit(1)
        finally:
            if hasattr(signal, "SIGALRM"):
                signal.alarm(0)
            took[v["compile"]] = max(took.get(v["compile"], 0), time.monotonic() - t0)
            cleanup(device)
    if many:
        if results:
            best = min(results, key=lambda r: r["median_step_s"])
            print(json.dumps(dict(best, fastest=best["variant"])), flush=True)
        else:
            print(json.dumps({"fastest": None, "error": "no variant ran"}), flush=True)
