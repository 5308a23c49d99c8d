"""The generation benchmark of the reference PyTorch model (`torch_ref.py sample`).

The standard-mode (zero-overhead) autoregressive rollout of nf_model::sample
(DESIGN.md §3 "Inference"), on the modules of torch_ref.py, written as a
PyTorch expert would time it:

  * the rollout: a commit pass of the clean context (video tokens, plus the
    given action tokens when the model has an action stream) at t = 0 that
    caches every block's self-attention keys/values (post-RMSNorm, post-RoPE);
    then per chunk `steps` Euler steps on euler_sigmas(shift, steps), each a
    pass of the noisy chunk's video tokens (t = 1000 sigma) attending
    [cached clean keys ; their own keys], head -> velocity, x += v (s' - s);
    then a commit pass of the generated chunk (and its actions) appending to
    the cache (the last chunk is not committed: nothing follows it). Text
    cross-attention K/V once per rollout; optional text CFG as one doubled
    batch (null text = zeros), v = v_u + s (v_c - v_u); initial noise from our
    keyed RNG (`KeyedRng`, model/src/rng.rs), key [0x5A, first_sample + b, chunk].
  * GPU-resident: RoPE tables, sigmas, the time embeddings and adaLN
    modulation of every step and of the clean streams, the initial noise and
    the (rare) masks are built on the device before the timer; the KV cache
    is preallocated per block, (bx, H, Lmax, Dh), and written in place (no
    torch.cat growth): a pass writes its own keys at the cache's end and
    attends one contiguous slice of it.
  * attention without masks where the rules allow it (all of the denoising
    passes; a commit of video + actions runs two unmasked SDPA calls: the
    video queries see [cache ; own video], the action queries
    [cache ; own video ; own actions]; the window is a slice start, the cache
    being kept in block order). Only the context prefill of several chunks or
    with actions uses a boolean mask. F.scaled_dot_product_attention picks its
    backend (--sdpa to force one).
  * self-attention q/k/v as one fused GEMM (the three weights re-pointed into
    one buffer, no copy kept); the commit pass skips what nothing reads (the
    last block's attention output, cross-attention and FFN).
  * bf16 weights, torch.inference_mode(), torch.compile of the block
    (`--compile-scope block`: one graph shared by every block) or of the whole
    pass (`pass`: one Euler step / one commit per graph), modes none /
    default / max-autotune-no-cudagraphs / reduce-overhead (CUDA graphs; the
    cache buffers are marked static); the cache length changes per chunk and
    is dynamic (`--dynamic auto`, dynamo's automatic dynamic ints) or
    specialised per chunk (`static`). A whole warm-up rollout compiles every
    shape before the timer.

Measured (H100, torch 2.11, small, actions given, B = 1, M = 2, 24x20 latents, K = 4, 25 steps;
bench/results/torch-sample-h100/): ms per denoising pass eager 14.3, default:block 6.2,
default:pass 4.5, reduce-overhead:block 2.5, reduce-overhead:pass 1.13 (34.8 chunks/s); a pass
of 240 tokens is launch-bound, so CUDA graphs decide it. The cache length is left to dynamo's
automatic dynamic ints (one static graph for the first chunk, one dynamic graph after): no
padding to Lmax, whose masked attention would cost every pass the whole cache. The pass scope
compiles all blocks inlined (130-140 s of warm-up at 12 layers, more at 30); the block scope
compiles one block whatever the depth (~30 s).

    python3 bench/torch_ref.py sample --preset small --chunks 4 --steps 25 \
        [--cfg-scale 5] [--actions] --variants none,default --repeats 3 --json out.json
"""
import time

_T0 = time.monotonic()  # --deadline-s counts from here, torch's import included

import argparse
import gc
import json
import math
import signal
import statistics
import sys
import traceback

import numpy as np
import torch
import torch.nn.functional as F

from torch_ref import PRESETS, Cfg, Model, ln, rms, rope, rope_table, video_pos, sinusoid, patchify, unpatchify

SAMPLE_NOISE = 0x5A  # nf_model::sample::SAMPLE_NOISE
TIMESTEP_SCALE = 1000.0  # nf_model::schedule::TIMESTEP_SCALE
COMPILE_MODES = ("none", "default", "max-autotune-no-cudagraphs", "reduce-overhead")
SCOPES = ("block", "pass")
DYNAMICS = ("auto", "static")

# ---------------------------------------------------------------- keyed RNG (model/src/rng.rs)

_M64 = (1 << 64) - 1


def _splitmix64(st):
    st = (st + 0x9E3779B97F4A7C15) & _M64
    z = st
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _M64
    return st, z ^ (z >> 31)


class KeyedRng:
    """xoshiro256++ seeded through SplitMix64, as nf_model::rng::Rng (`keyed`, `normals_f32`)."""

    def __init__(self, seed):
        st, s = seed & _M64, []
        for _ in range(4):
            st, v = _splitmix64(st)
            s.append(v)
        self.s = s

    @classmethod
    def keyed(cls, seed, key):
        st = (seed ^ 0x5851F42D4C957F2D) & _M64
        st, h = _splitmix64(st)
        for k in key:
            st ^= (k + h) & _M64
            st, h = _splitmix64(st)
        return cls(h)

    def u64s(self, n):
        """The next n outputs, as a numpy uint64 array."""
        s0, s1, s2, s3 = self.s
        out = [0] * n
        for i in range(n):
            x = (s0 + s3) & _M64
            out[i] = ((((x << 23) | (x >> 41)) & _M64) + s0) & _M64
            t = (s1 << 17) & _M64
            s2 ^= s0
            s3 ^= s1
            s1 ^= s2
            s0 ^= s3
            s2 ^= t
            s3 = ((s3 << 45) | (s3 >> 19)) & _M64
        self.s = [s0, s1, s2, s3]
        return np.array(out, dtype=np.uint64)

    def normals_f32(self, n):
        """n standard normals: Box-Muller on pairs of 53-bit uniforms, both values used (r cos, then r sin)."""
        pairs = (n + 1) // 2
        u = (self.u64s(2 * pairs) >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))
        u1, u2 = 1.0 - u[0::2], u[1::2]
        r = np.sqrt(-2.0 * np.log(u1))
        a = 2.0 * math.pi * u2
        z = np.empty(2 * pairs, dtype=np.float64)
        z[0::2], z[1::2] = r * np.cos(a), r * np.sin(a)
        return z[:n].astype(np.float32)


def initial_noise(seed, first_sample, batch, chunk, shape):
    """Rollout::initial_noise: (B, C, M, H, W) for absolute chunk index `chunk` (context chunks included)."""
    per = int(np.prod(shape))
    v = [KeyedRng.keyed(seed, [SAMPLE_NOISE, first_sample + b, chunk]).normals_f32(per) for b in range(batch)]
    return torch.from_numpy(np.stack(v).reshape(batch, *shape))


def euler_sigmas(shift, steps):
    """nf_model::schedule::euler_sigmas: linspace(1, 0, steps + 1), shifted."""
    out = []
    for i in range(steps + 1):
        s = 1.0 - i / steps
        out.append(shift * s / (1.0 + (shift - 1.0) * s))
    return out


def allowed(bq, bk, nq, nk, window):
    """nf_model::mask::allowed over tag tensors."""
    cc = (~nq) & (~nk) & (bk <= bq)
    nc = nq & (~nk) & (bk < bq)
    nn_ = nq & nk & (bk == bq)
    return (cc | nc | nn_) & ((bq - bk).abs() <= window)


# ---------------------------------------------------------------- the block (inference form)

def block_fwd(blk, x, E, cos, sin, kc, vc, wpos: int, spans, tk, tv, kv_only: bool):
    """One Wan block over the pass's tokens x (bx, L, D), modulation E = table + time projection,
    (1 | L, 6, D) f32. Writes this pass's keys/values into the cache kc/vc (bx, H, Lmax, Dh) at
    [wpos, wpos + L); `spans` are (q0, q1, k0, k1, mask): the queries [q0, q1) attend cache
    positions [k0, k1) (their own keys included). `kv_only`: return after the cache write."""
    B, L, D = x.shape
    a1 = blk.attn1
    H, eps = a1.heads, blk.eps
    dt = x.dtype
    sh, sc, g, csh, csc, cg = E.unbind(-2)
    h = (ln(x, eps) * (1 + sc) + sh).to(dt)
    q, k, v = F.linear(h, blk.wqkv, blk.bqkv).split(D, -1)
    q = rms(q, a1.norm_q.weight, eps).view(B, L, H, -1)
    k = rms(k, a1.norm_k.weight, eps).view(B, L, H, -1)
    q, k = rope(q, cos, sin), rope(k, cos, sin)
    kc[:, :, wpos:wpos + L] = k.transpose(1, 2)
    vc[:, :, wpos:wpos + L] = v.view(B, L, H, -1).transpose(1, 2)
    if kv_only:
        return x
    qt = q.transpose(1, 2)
    outs = [F.scaled_dot_product_attention(qt[:, :, q0:q1], kc[:, :, k0:k1], vc[:, :, k0:k1], attn_mask=m)
            for (q0, q1, k0, k1, m) in spans]
    o = outs[0] if len(outs) == 1 else torch.cat(outs, 2)
    x = (x.float() + a1.to_out[0](o.transpose(1, 2).reshape(B, L, D)).float() * g).to(dt)
    if tk is not None:
        a2 = blk.attn2
        h = F.layer_norm(x.float(), (D,), blk.norm2.weight.float(), blk.norm2.bias.float(), eps).to(dt)
        q2 = rms(a2.to_q(h), a2.norm_q.weight, eps).view(B, L, H, -1).transpose(1, 2)
        x = x + a2.to_out[0](F.scaled_dot_product_attention(q2, tk, tv).transpose(1, 2).reshape(B, L, D))
    h = (ln(x, eps) * (1 + csc) + csh).to(dt)
    return (x.float() + blk.ffn(h).float() * cg).to(dt)


def time_emb(ce, t):
    """torch_ref.CondEmb.time in the weights' dtype: t (N,) f64 -> temb (N, D), proj (N, 6, D)."""
    w = ce.time_embedder.linear_1.weight
    temb = ce.time_embedder(sinusoid(t, ce.freq_dim).to(w.device, w.dtype))
    return temb, ce.time_proj(F.silu(temb)).view(t.shape[0], 6, -1)


def fuse_qkv(model):
    """Self-attention q/k/v as one (3D, D) GEMM; the three Linear weights become views into it."""
    for blk in model.blocks:
        a = blk.attn1
        w = torch.cat([a.to_q.weight, a.to_k.weight, a.to_v.weight]).detach()
        b = torch.cat([a.to_q.bias, a.to_k.bias, a.to_v.bias]).detach()
        blk.register_buffer("wqkv", w, persistent=False)
        blk.register_buffer("bqkv", b, persistent=False)
        D = w.shape[1]
        for i, lin in enumerate((a.to_q, a.to_k, a.to_v)):
            lin.weight = torch.nn.Parameter(w[i * D:(i + 1) * D], requires_grad=False)
            lin.bias = torch.nn.Parameter(b[i * D:(i + 1) * D], requires_grad=False)


# ---------------------------------------------------------------- the rollout

class Sampler:
    """A standard-mode rollout of `chunks` chunks after `context_chunks` clean ones, everything
    that does not depend on the inputs built on the device at construction."""

    def __init__(self, model: Model, *, batch, chunk_size, height, width, context_chunks, chunks, steps,
                 shift=5.0, window=64, cfg_scale=None, actions=False, seed=0, first_sample=0,
                 compile_mode="none", scope="block", dynamic="auto"):
        c = model.c
        p = next(model.parameters())
        self.model, self.c, self.dev, self.dt = model, c, p.device, p.dtype
        self.B, self.M, self.Hl, self.Wl = batch, chunk_size, height, width
        self.c0, self.K, self.steps, self.window = context_chunks, chunks, steps, window
        self.cfg_scale, self.seed, self.first_sample = cfg_scale, seed, first_sample
        self.text = c.text_dim > 0
        self.acts = actions
        if actions and c.action_dim == 0:
            raise ValueError("actions given but the model is video-only (action_dim = 0)")
        if not actions and c.action_dim > 0:
            raise ValueError("the model has an action stream but no actions were given")
        if cfg_scale is not None and not self.text:
            raise ValueError("text CFG needs a text-conditioned model")
        ph, pw = c.patch[1], c.patch[2]
        assert height % ph == 0 and width % pw == 0
        self.ph, self.pw, self.gh, self.gw = ph, pw, height // ph, width // pw
        self.hw = self.gh * self.gw
        self.apf = c.apf if actions else 0
        self.nv, self.na = chunk_size * self.hw, chunk_size * self.apf  # tokens of one chunk
        self.P = self.nv + self.na
        self.bx = batch * (2 if cfg_scale is not None else 1)
        H, Dh, dev = c.heads, c.hd, self.dev
        fuse_qkv(model)

        # cache: per block (bx, H, Lmax, Dh); committed tokens in block order
        self.Lmax = (context_chunks + chunks - 1) * self.P + self.nv
        self.kc = [torch.empty(self.bx, H, self.Lmax, Dh, device=dev, dtype=self.dt) for _ in model.blocks]
        self.vc = [torch.empty_like(t) for t in self.kc]
        if compile_mode == "reduce-overhead":
            for t in self.kc + self.vc:
                torch._dynamo.mark_static_address(t)
        self.cache_bytes = sum(t.numel() * t.element_size() for t in self.kc + self.vc)  # allocated
        # held after the last commit, as nf_model's peak_cache_bytes counts it (no window eviction here)
        self.cache_bytes_committed = self.cache_bytes * (self.Lmax - self.nv) // self.Lmax
        self.text_cache_bytes = 2 * len(model.blocks) * self.bx * c.text_len * c.dim * self.kc[0].element_size() \
            if self.text else 0
        blocks = []  # block id of every committed cache position (host; for the window's slice starts)

        def block_of(chunk, action):
            return 2 * chunk + int(action)

        def first_visible(qblock):  # first cache position a query of block qblock may see
            return int(np.searchsorted(np.asarray(blocks, dtype=np.int64), qblock - window, side="left"))

        f64 = torch.float64
        ce = model.condition_embedder
        with torch.inference_mode():
            # sigmas and the time embedding / modulation of every step, per block
            self.sig = euler_sigmas(shift, steps)
            self.dts = torch.tensor([self.sig[s + 1] - self.sig[s] for s in range(steps)], dtype=torch.float32,
                                    device=dev)
            tt = TIMESTEP_SCALE * torch.tensor(self.sig[:steps], dtype=f64)
            temb, proj = time_emb(ce, tt)  # (steps, D), (steps, 6, D)
            self.temb = temb.float()
            tabs = torch.stack([b.scale_shift_table[0].float() for b in model.blocks])  # (layers, 6, D)
            self.E_noisy = (tabs[:, None] + proj.float()[None]).contiguous()  # (layers, steps, 6, D)
            _, p0 = time_emb(ce, torch.zeros(1, dtype=f64))
            segs = [(p0.float()[0], self.nv)]
            if actions:
                _, pa = time_emb(model.condition_embedder_action, torch.zeros(1, dtype=f64))
                segs.append((pa.float()[0], self.na))

            def commit_E(nchunks):  # per-token modulation of nchunks clean chunks, chunk-interleaved
                per = torch.cat([pr[None].expand(n, -1, -1) for pr, n in segs])  # (P, 6, D)
                per = per.repeat(nchunks, 1, 1)
                return (tabs[:, None] + per[None]).contiguous()  # (layers, L, 6, D)

            self.E_commit = commit_E(1)
            self.E_prefill = commit_E(context_chunks)

            def chunk_pos(ci):  # RoPE positions of chunk ci's clean tokens: video, then actions
                pos = [video_pos(chunk_size, self.gh, self.gw, float(ci * chunk_size))]
                if actions:
                    a = self.apf
                    fr = (torch.arange(chunk_size, dtype=f64)[:, None] + ci * chunk_size) + \
                        torch.arange(1, a + 1, dtype=f64)[None] / (a + 1)
                    fr = fr.flatten()
                    pos.append(torch.stack([fr, -torch.ones_like(fr), -torch.ones_like(fr)], 1))
                return torch.cat(pos)

            # prefill: the context chunks interleaved [v0 a0 v1 a1 ...] (block order), one pass
            pos = torch.cat([chunk_pos(ci) for ci in range(context_chunks)])
            tags = []
            for ci in range(context_chunks):
                tags += [block_of(ci, False)] * self.nv + [block_of(ci, True)] * self.na
            self.pre_rope = rope_table(pos, Dh, c.theta, dev)
            t = torch.tensor(tags, device=dev)
            cl = torch.zeros_like(t, dtype=torch.bool)
            m = allowed(t[:, None], t[None, :], cl[:, None], cl[None, :], window)
            self.pre_spans = [(0, len(tags), 0, len(tags), None if bool(m.all()) else m)]
            self.pre_len = len(tags)
            blocks += tags

            # per generated chunk: its noisy pass and its commit (all but the last)
            self.plan = []
            for k in range(chunks):
                ci = context_chunks + k
                L0 = len(blocks)
                noisy = dict(rope=rope_table(video_pos(chunk_size, self.gh, self.gw, float(ci * chunk_size)), Dh,
                                             c.theta, dev),
                             wpos=L0, spans=[(0, self.nv, first_visible(block_of(ci, False)), L0 + self.nv, None)])
                commit = None
                if k + 1 < chunks:
                    spans = [(0, self.nv, first_visible(block_of(ci, False)), L0 + self.nv, None)]
                    if actions:
                        spans.append((self.nv, self.P, first_visible(block_of(ci, True)), L0 + self.P, None))
                    commit = dict(rope=rope_table(chunk_pos(ci), Dh, c.theta, dev), wpos=L0, spans=spans)
                    blocks += [block_of(ci, False)] * self.nv + [block_of(ci, True)] * self.na
                self.plan.append((noisy, commit))
            assert len(blocks) + self.nv == self.Lmax
        self.cudagraphs = compile_mode == "reduce-overhead"
        self.block, self.step_fn, self.commit_fn = block_fwd, self._step, self._commit
        if compile_mode != "none":
            for key in ("recompile_limit", "cache_size_limit"):  # graphs per pass kind (and per chunk if static)
                if hasattr(torch._dynamo.config, key):
                    setattr(torch._dynamo.config, key, max(getattr(torch._dynamo.config, key), 64))
            kw = {} if compile_mode == "default" else {"mode": compile_mode}
            if dynamic == "static":
                kw["dynamic"] = False
            if scope == "block":
                self.block = torch.compile(block_fwd, **kw)
            else:
                self.step_fn = torch.compile(self._step, **kw)
                self.commit_fn = torch.compile(self._commit, **kw)

    # ---- pieces

    def _dup(self, t):  # both CFG branches see the same tokens
        return torch.cat([t, t]) if self.bx != self.B else t

    def _embed(self, x):  # (B, C, F, H, W) f32 -> (bx, F h w, D)
        return self._dup(self.model.patch_embedding_mlp(patchify(x.to(self.dt), self.ph, self.pw)))

    def _embed_actions(self, a):  # (B, F, A, ad) -> (bx, F A, D)
        B, F_, A, ad = a.shape
        return self._dup(self.model.action_embedder(a.to(self.dt).reshape(B, F_ * A, ad)))

    def _blocks(self, x, E, cos, sin, wpos, spans, commit):
        nb = len(self.model.blocks)
        for l, blk in enumerate(self.model.blocks):
            tk, tv = (self.tkv[l] if self.text else (None, None))
            x = self.block(blk, x, E[l], cos, sin, self.kc[l], self.vc[l], wpos, spans, tk, tv,
                           commit and l == nb - 1)
        return x

    def _step(self, x, E_s, temb_s, dt_s, cos, sin, wpos: int, spans):
        """One Euler step of the noisy chunk x (B, C, M, H, W) f32: x + v dt."""
        m = self.model
        h = self._blocks(self._embed(x), E_s, cos, sin, wpos, spans, False)
        v = unpatchify(m.head(h, temb_s[None], m.proj_out), self.c.c, self.M, self.Hl, self.Wl, self.ph,
                       self.pw).float()
        if self.cfg_scale is not None:
            vc, vu = v[:self.B], v[self.B:]
            v = vu + (vc - vu) * self.cfg_scale
        return x + v * dt_s

    def _commit(self, x, a, E, cos, sin, wpos: int, spans):
        """A clean pass (t = 0) of x (B, C, n M, H, W) (and actions a (B, n M, A, ad)) writing the cache."""
        tok = self._embed(x)
        if a is not None:
            n = x.shape[2] // self.M
            ta = self._embed_actions(a)
            if n == 1:
                tok = torch.cat([tok, ta], 1)
            else:  # chunk-interleaved: [v0 a0 v1 a1 ...]
                tok = torch.cat([t for i in range(n) for t in (tok[:, i * self.nv:(i + 1) * self.nv],
                                                                ta[:, i * self.na:(i + 1) * self.na])], 1)
        self._blocks(tok, E, cos, sin, wpos, spans, True)

    def _call(self, fn, *args):
        if self.cudagraphs:
            torch.compiler.cudagraph_mark_step_begin()
        out = fn(*args)
        return out.clone() if (self.cudagraphs and out is not None) else out

    # ---- the rollout

    def start(self, text):
        """Rollout::new: the projected text's cross-attention K/V per block ([cond ; null] with CFG)."""
        self.tkv = None
        if not self.text:
            return
        m = self.model
        t = m.condition_embedder.text_embedder(text.to(self.dt))
        if self.cfg_scale is not None:
            t = torch.cat([t, m.condition_embedder.text_embedder(torch.zeros_like(text).to(self.dt))])
        bx, Lt, D = t.shape
        self.tkv = []
        for blk in m.blocks:
            a2 = blk.attn2
            k = rms(a2.to_k(t), a2.norm_k.weight, blk.eps).view(bx, Lt, a2.heads, -1).transpose(1, 2).contiguous()
            v = a2.to_v(t).view(bx, Lt, a2.heads, -1).transpose(1, 2).contiguous()
            self.tkv.append((k, v))

    def prefill(self, context, actions):
        """The commit pass of the clean context (B, C, c0 M, H, W)."""
        a = actions[:, :self.c0 * self.M] if self.acts else None
        cos, sin = self.pre_rope
        self._call(self.commit_fn, context, a, self.E_prefill, cos, sin, 0, self.pre_spans)

    def denoise(self, k, noise):
        """Chunk k's trajectory from its initial noise (B, C, M, H, W) f32."""
        nz, _ = self.plan[k]
        cos, sin = nz["rope"]
        x = noise
        for s in range(self.steps):
            x = self._call(self.step_fn, x, self.E_noisy[:, s], self.temb[s], self.dts[s], cos, sin, nz["wpos"],
                           nz["spans"])
        return x

    def commit(self, k, x, actions):
        _, cm = self.plan[k]
        f0 = (self.c0 + k) * self.M
        a = actions[:, f0:f0 + self.M] if self.acts else None
        cos, sin = cm["rope"]
        self._call(self.commit_fn, x, a, self.E_commit, cos, sin, cm["wpos"], cm["spans"])

    def noise(self):
        """The initial noise of every chunk (K, B, C, M, H, W), on the device."""
        shape = (self.c.c, self.M, self.Hl, self.Wl)
        with torch.inference_mode():
            return torch.stack([initial_noise(self.seed, self.first_sample, self.B, self.c0 + k, shape)
                            for k in range(self.K)]).to(self.dev)

    def rollout(self, context, text, actions, noise, marks=None):
        """generate(): prefill, then K trajectories, each committed but the last; returns (B, C, K M, H, W).
        `marks(tag)` is called after the prefill and after each chunk's trajectory and commit."""
        mark = marks or (lambda tag: None)
        with torch.inference_mode():
            # inference tensors throughout: a compiled pass guards on the dispatch keys of its inputs
            context, text, actions, noise = (t.clone() if t is not None and not t.is_inference() else t
                                             for t in (context, text, actions, noise))
            self.start(text)
            self.prefill(context, actions)
            mark("prefill")
            out = []
            for k in range(self.K):
                x = self.denoise(k, noise[k])
                mark("denoise")
                if k + 1 < self.K:
                    self.commit(k, x, actions)
                mark("commit")
                out.append(x)
            return torch.cat(out, 2)


# ---------------------------------------------------------------- the benchmark

def build_model(a, device, dtype, depths=0):
    p = dict(PRESETS[a.preset])
    if a.layers:
        p["layers"] = a.layers
        p["fusion_layers"] = [l for l in p["fusion_layers"] if l < a.layers] or [a.layers - 1]
    p["depths"] = depths  # standard mode: the MCP modules unused (sample::strip_mcp)
    if not a.actions:
        p["action_dim"] = 0
    c = Cfg(p)
    torch.manual_seed(a.seed)
    with torch.device(device):
        model = Model(c)
    model.to(dtype).eval().requires_grad_(False)
    return model


class Marks:
    """CUDA events (or host clocks on the CPU) at the rollout's boundaries; no sync in between."""

    def __init__(self, cuda):
        self.cuda, self.ev = cuda, []

    def start(self):
        self.ev = [("start", self._now())]

    def _now(self):
        if self.cuda:
            e = torch.cuda.Event(enable_timing=True)
            e.record()
            return e
        return time.perf_counter()

    def __call__(self, tag):
        self.ev.append((tag, self._now()))

    def times(self):
        """(tag, seconds since the previous mark) after a sync."""
        out = []
        for (_, a), (tag, b) in zip(self.ev, self.ev[1:]):
            out.append((tag, a.elapsed_time(b) / 1e3 if self.cuda else b - a))
        return out


_FIRST = {}


def run_variant(a, v, device, rec):
    """Build, warm up and time one variant, filling `rec` as it goes (a deadline keeps what was measured)."""
    cuda = device.type == "cuda"
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    dtype = {"bf16": torch.bfloat16, "f32": torch.float32}[a.dtype if a.dtype != "auto" else
                                                          ("bf16" if cuda else "f32")]
    model = build_model(a, device, dtype)
    c = model.c
    samp = Sampler(model, batch=a.batch, chunk_size=a.chunk_size, height=a.height, width=a.width,
                   context_chunks=a.context_chunks, chunks=a.chunks, steps=a.steps, shift=a.shift, window=a.window,
                   cfg_scale=a.cfg_scale, actions=a.actions, seed=a.seed, compile_mode=v["compile"],
                   scope=v["scope"], dynamic=v["dynamic"])
    g = torch.Generator(device=device).manual_seed(a.seed)
    B, M = a.batch, a.chunk_size
    context = torch.randn(B, c.c, a.context_chunks * M, a.height, a.width, device=device, generator=g)
    text = torch.randn(B, c.text_len, c.text_dim, device=device, generator=g) if c.text_dim > 0 else None
    actions = torch.randn(B, (a.context_chunks + a.chunks) * M, c.apf, c.action_dim, device=device,
                          generator=g) if a.actions else None
    t0 = time.perf_counter()
    noise = samp.noise()
    rec.update({"noise_s": time.perf_counter() - t0})
    rec.update({
        "impl": "torch-compile" if v["compile"] != "none" else "torch-eager", "preset": a.preset,
        "layers": c.layers, "dim": c.dim, "batch": B, "cfg": a.cfg_scale, "actions": a.actions,
        "chunk_size": M, "height": a.height, "width": a.width, "context_chunks": a.context_chunks,
        "chunks": a.chunks, "steps": a.steps, "window": a.window, "dtype": str(dtype).replace("torch.", ""),
        "compile": v["compile"], "compile_scope": v["scope"] if v["compile"] != "none" else None,
        "dynamic": v["dynamic"] if v["compile"] != "none" else None, "sdpa": a.sdpa,
        "tokens_per_chunk": {"video": samp.nv, "action": samp.na}, "cache_len_max": samp.Lmax,
        "passes_per_rollout": {"prefill": 1, "denoise": a.chunks * a.steps, "commit": a.chunks - 1},
        "cache_bytes": samp.cache_bytes, "cache_bytes_committed": samp.cache_bytes_committed,
        "text_cache_bytes": samp.text_cache_bytes, "params": sum(p.numel() for p in model.parameters()),
        "device": torch.cuda.get_device_name() if cuda else "cpu", "torch": torch.__version__,
    })
    ctx = sdpa_context(a.sdpa)
    marks = Marks(cuda)
    with ctx:
        t0 = time.perf_counter()
        # CUDA graph trees warm a shape up once, then record it: two rollouts before the timer
        warm = a.warmup if a.warmup is not None else (2 if v["compile"] == "reduce-overhead" else 1)
        rec["warmup_rollouts"] = warm
        for _ in range(warm):
            out = samp.rollout(context, text, actions, noise)
        sync()
        rec["warmup_s"] = time.perf_counter() - t0
        if cuda:
            torch.cuda.reset_peak_memory_stats()
        walls, per = [], []
        for _ in range(a.repeats):
            sync()
            t0 = time.perf_counter()
            marks.start()
            out = samp.rollout(context, text, actions, noise, marks)
            sync()
            walls.append(time.perf_counter() - t0)
            per.append(marks.times())
            summarize(rec, walls, per, a)
    rec["finite"] = bool(torch.isfinite(out).all())
    rec["out_shape"] = list(out.shape)
    # every variant rolls out the same weights, inputs and noise: a broken one (a cache write lost in a
    # CUDA graph, say) shows as a difference from the first variant's latents
    out = out.float().cpu()
    if "out" not in _FIRST:
        _FIRST.update(out=out, variant=rec["variant"])
    else:
        rec["max_abs_diff_vs_first"] = {_FIRST["variant"]: (out - _FIRST["out"]).abs().max().item()}
    rec["out_abs_mean"] = out.abs().mean().item()
    if cuda:
        rec["peak_allocated_gib"] = torch.cuda.max_memory_allocated() / 2 ** 30
        rec["peak_reserved_gib"] = torch.cuda.max_memory_reserved() / 2 ** 30
    return rec


def summarize(rec, walls, per, a):
    """The medians over the repeats so far: per chunk its trajectory and (all but the last) its commit."""
    med = statistics.median
    chunk, den, com = [], [], []
    for p in per:
        ts = [t for _, t in p[1:]]  # denoise, commit, denoise, commit, ...
        for i in range(a.chunks):
            d, cm = ts[2 * i], ts[2 * i + 1]
            den.append(d)
            chunk.append(d + cm)
            if i + 1 < a.chunks:
                com.append(cm)
    after = [sum(t for _, t in p[1:]) for p in per]  # rollout minus prefill, per repeat
    rec.update({
        "repeats_done": len(walls), "rollout_s": med(walls), "rollout_all_s": walls,
        # as `worker bench-generate`: chunks / (rollout - prefill), per-pass = (rollout - prefill) / denoise passes
        "chunks_per_s": med([a.chunks / t for t in after]),
        "chunks_per_s_with_prefill": a.chunks / med(walls),
        "chunk_latency_s": med(chunk), "prefill_s": med([p[0][1] for p in per]),
        "ms_per_denoise_pass": 1e3 * med(den) / a.steps,
        "ms_per_pass_incl_commits": 1e3 * med(after) / (a.chunks * a.steps),
        "ms_per_commit_pass": 1e3 * med(com) if com else None,
    })


def sdpa_context(name):
    import contextlib
    if name == "auto":
        return contextlib.nullcontext()
    from torch.nn.attention import SDPBackend, sdpa_kernel
    b = {"flash": SDPBackend.FLASH_ATTENTION, "efficient": SDPBackend.EFFICIENT_ATTENTION,
         "cudnn": SDPBackend.CUDNN_ATTENTION, "math": SDPBackend.MATH}[name]
    # masked SDPA (only the context prefill of several chunks or with actions) needs a mask-capable fallback
    return sdpa_kernel([b, SDPBackend.EFFICIENT_ATTENTION, SDPBackend.MATH])


def parse_variants(a):
    """--variants: a comma list of COMPILE[:block|pass][:auto|static]; the flags give what an item leaves out."""
    base = {"compile": a.compile, "scope": a.compile_scope, "dynamic": a.dynamic}
    if not a.variants:
        return [base]
    out = []
    for it in a.variants.split(","):
        parts = it.strip().split(":")
        v = dict(base)
        if parts[0] not in COMPILE_MODES:
            sys.exit(f"bad variant {it!r}: want COMPILE[:SCOPE][:DYNAMIC], COMPILE in {COMPILE_MODES}")
        v["compile"] = parts[0]
        for o in parts[1:]:
            if o in SCOPES:
                v["scope"] = o
            elif o in DYNAMICS:
                v["dynamic"] = o
            else:
                sys.exit(f"bad option {o!r} in variant {it!r} (scopes {SCOPES}, dynamic {DYNAMICS})")
        out.append(v)
    return out


def vname(v):
    if v["compile"] == "none":
        return "none"
    return f"{v['compile']}:{v['scope']}:{v['dynamic']}"


class Deadline(Exception):
    pass


def _alarm(signum, frame):
    raise Deadline("deadline reached")


def cleanup(device):
    gc.collect()
    torch._dynamo.reset()
    if device.type == "cuda":
        torch.cuda.empty_cache()


def add_args(ap):
    ap.add_argument("--preset", default="small", choices=PRESETS)
    ap.add_argument("--layers", type=int, default=0, help="override the preset's number of blocks")
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--chunk-size", type=int, default=2, help="latent frames per chunk M")
    ap.add_argument("--height", type=int, default=24, help="latent height (the training bench's)")
    ap.add_argument("--width", type=int, default=20, help="latent width (the training bench's)")
    ap.add_argument("--context-chunks", type=int, default=1)
    ap.add_argument("--chunks", type=int, default=4, help="chunks K generated after the context")
    ap.add_argument("--steps", type=int, default=25, help="Euler steps per chunk")
    ap.add_argument("--shift", type=float, default=5.0, help="s_main of the Euler sigmas")
    ap.add_argument("--window", type=int, default=64, help="attention window, block-id units")
    ap.add_argument("--cfg-scale", type=float, default=None, help="text CFG scale (off by default)")
    ap.add_argument("--actions", action="store_true", help="the model has an action stream; random given actions")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--compile", nargs="?", const="default", default="none", choices=COMPILE_MODES)
    ap.add_argument("--compile-scope", default="block", choices=SCOPES,
                    help="compile each block (one graph for all) or the whole pass (one Euler step / commit)")
    ap.add_argument("--dynamic", default="auto", choices=DYNAMICS,
                    help="the per-chunk cache length: dynamo's automatic dynamic ints, or one graph per length")
    ap.add_argument("--sdpa", default="auto", choices=["auto", "flash", "efficient", "cudnn", "math"])
    ap.add_argument("--variants", default="", help="comma list of COMPILE[:block|pass][:auto|static]")
    ap.add_argument("--warmup", type=int, default=None,
                    help="whole rollouts before the timed ones (default 1; 2 with reduce-overhead)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", default=None, help="also write the records here")
    ap.add_argument("--deadline-s", type=float, default=0, help="skip the variants that would end past it")
    ap.add_argument("--device", default="auto", help="auto: cuda if available, else cpu")
    ap.add_argument("--dtype", default="auto", choices=["auto", "bf16", "f32"], help="auto: bf16 on cuda, f32 on cpu")


def cmd_sample(a):
    start = getattr(a, "t0", None) or time.monotonic()
    device = torch.device(a.device if a.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu"))
    if device.type == "cuda":
        torch.set_float32_matmul_precision("high")
    variants = parse_variants(a)
    results, records, took = [], [], {}
    if a.deadline_s and hasattr(signal, "SIGALRM"):
        signal.signal(signal.SIGALRM, _alarm)
    stop = False
    for v in variants:
        name = vname(v)
        rec = {"variant": name}
        left = a.deadline_s - (time.monotonic() - start) if a.deadline_s else None
        est = took.get(v["compile"]) or (max(took.values()) if took else 0)
        if stop or (left is not None and (left <= 1 or est > left)):
            rec["skipped"] = "deadline" if stop else f"deadline: {left:.0f} s left, about {est:.0f} s needed"
            print(json.dumps(rec), flush=True)
            records.append(rec)
            continue
        t0 = time.monotonic()
        try:
            if left is not None and hasattr(signal, "SIGALRM"):
                signal.alarm(max(1, int(left)))
            run_variant(a, v, device, rec)
            results.append(rec)
        except Deadline:
            rec["error"] = "deadline reached mid-variant"
            if rec.get("repeats_done"):
                results.append(rec)
            stop = True
        except Exception as e:  # noqa: BLE001: one variant's failure (OOM, compile error) is a record, not the end
            rec["error"] = f"{type(e).__name__}: {e}"[:2000]
            traceback.print_exc(file=sys.stderr)
        finally:
            if hasattr(signal, "SIGALRM"):
                signal.alarm(0)
            took[v["compile"]] = max(took.get(v["compile"], 0), time.monotonic() - t0)
            print(json.dumps(rec), flush=True)
            records.append(rec)
            cleanup(device)
    best = min((r for r in results if "rollout_s" in r), key=lambda r: r["rollout_s"], default=None)
    summary = {"fastest": best["variant"] if best else None}
    if best:
        summary.update({k: best[k] for k in ("rollout_s", "chunks_per_s", "chunk_latency_s", "ms_per_denoise_pass")})
    print(json.dumps(summary), flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"variants": records, **summary}, f, indent=2)
    if not results:
        sys.exit(1)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_args(ap)
    a = ap.parse_args()
    a.t0 = _T0
    cmd_sample(a)


if __name__ == "__main__":
    main()
