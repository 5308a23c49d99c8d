"""Checks the PyTorch rollout of bench/torch_sample.py (the generation benchmark's baseline), f32 on the CPU:

  1. against a naive rollout written here from torch_ref.Block alone (no KV cache: every pass
     recomputes the whole sequence [committed clean chunks, in our sampler's order | noisy chunk]
     under the full training mask): the cache, its window slicing, the chunk-interleaved prefill,
     the split commit attention and CFG, for several settings;
  2. (--compile) the compiled variants against the eager one;
  3. against our Rust sampler: a tiny-preset checkpoint (our tensor names: torch_ref.Model's
     state_dict) and one synthetic Parquet clip (DESIGN.md §4) are written to a temp dir,
     `target/debug/worker generate ... --mode standard --out gen.safetensors` runs on them
     (the binary is polled for up to --wait-s; it is never built here), and its `generated`
     latents are compared with this rollout on the same weights, context, text, actions and
     keyed initial noise.

    python3 bench/check_torch_sample.py [--compile] [--worker target/debug/worker] [--wait-s 0]
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import torch

from torch_ref import PRESETS, Cfg, Model, rope_table, video_pos, patchify, unpatchify
from torch_sample import Sampler, allowed, euler_sigmas, initial_noise, TIMESTEP_SCALE

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def tiny_model(seed, actions=True, text=True):
    p = dict(PRESETS["tiny"])
    if not actions:
        p["action_dim"] = 0
    if not text:
        p["text_dim"] = 0
    torch.manual_seed(seed)
    m = Model(Cfg(p))
    with torch.no_grad():  # norms away from 1 / 0, so that a swapped name shows
        for n, t in m.named_parameters():
            if "norm" in n:
                t.add_(0.2 * torch.randn_like(t))
    return m.eval().requires_grad_(False)


# ---------------------------------------------------------------- the naive rollout

def naive_rollout(model, context, text, actions, *, M, K, steps, shift=5.0, window=64, cfg_scale=None, seed=0,
                  first_sample=0):
    """generate() by full recomputation: no cache, torch_ref.Block.forward with per-token modulation."""
    c = model.c
    B, C, F0, H, W = context.shape
    ph, pw = c.patch[1], c.patch[2]
    gh, gw = H // ph, W // pw
    hw = gh * gw
    apf = c.apf if actions is not None else 0
    ce = model.condition_embedder
    f64 = torch.float64
    bx = 2 * B if cfg_scale is not None else B
    dup = (lambda t: torch.cat([t, t])) if bx != B else (lambda t: t)
    txt = None
    if c.text_dim > 0:
        txt = ce.text_embedder(text)
        if cfg_scale is not None:
            txt = torch.cat([txt, ce.text_embedder(torch.zeros_like(text))])
    _, p0 = ce.time(torch.zeros(1, dtype=f64))
    pa0 = model.condition_embedder_action.time(torch.zeros(1, dtype=f64))[1] if apf else None

    def act_pos(f, off):
        fr = (torch.arange(f, dtype=f64)[:, None] + off) + torch.arange(1, apf + 1, dtype=f64)[None] / (apf + 1)
        fr = fr.flatten()
        return torch.stack([fr, -torch.ones_like(fr), -torch.ones_like(fr)], 1)

    # committed segments, in our sampler's order: per commit [video of its frames | their actions]
    clean = []  # (tokens (bx, n, D), mods (n, 6, D), pos (n, 3), block ids (n,))

    def commit(x0, f0):
        f = x0.shape[2]
        fr = torch.arange(f0, f0 + f)
        clean.append((dup(model.patch_embedding_mlp(patchify(x0, ph, pw))), p0.expand(f * hw, -1, -1),
                      video_pos(f, gh, gw, float(f0)), (2 * (fr // M)).repeat_interleave(hw)))
        if apf:
            a = actions[:, f0:f0 + f]
            clean.append((dup(model.action_embedder(a.reshape(B, f * apf, -1))), pa0.expand(f * apf, -1, -1),
                          act_pos(f, float(f0)), (2 * (fr // M) + 1).repeat_interleave(apf)))

    commit(context, 0)
    sig = euler_sigmas(shift, steps)
    out = []
    for k in range(K):
        ci = F0 // M + k
        x = initial_noise(seed, first_sample, B, ci, (C, M, H, W))
        n = M * hw
        for s in range(steps):
            temb, pr = ce.time(torch.tensor([TIMESTEP_SCALE * sig[s]], dtype=f64))
            seq = torch.cat([t for t, _, _, _ in clean] + [dup(model.patch_embedding_mlp(patchify(x, ph, pw)))], 1)
            mods = torch.cat([m for _, m, _, _ in clean] + [pr.expand(n, -1, -1)])[None].expand(bx, -1, -1, -1)
            pos = torch.cat([p for _, _, p, _ in clean] + [video_pos(M, gh, gw, float(ci * M))])
            blk = torch.cat([b for _, _, _, b in clean] + [torch.full((n,), 2 * ci)])
            noisy = torch.cat([torch.zeros(len(blk) - n, dtype=torch.bool), torch.ones(n, dtype=torch.bool)])
            mask = allowed(blk[:, None], blk[None, :], noisy[:, None], noisy[None, :], window)
            cs = rope_table(pos, c.hd, c.theta, "cpu")
            h = seq
            for b in model.blocks:
                h = b(h, txt, mods, cs, mask)
            v = unpatchify(model.head(h[:, -n:], temb, model.proj_out), C, M, H, W, ph, pw).float()
            if cfg_scale is not None:
                v = v[B:] + (v[:B] - v[B:]) * cfg_scale
            x = x + v * (sig[s + 1] - sig[s])
        out.append(x)
        if k + 1 < K:
            commit(x, ci * M)
    return torch.cat(out, 2)


def fast_rollout(model, context, text, actions, *, M, K, steps, window=64, cfg_scale=None, seed=0, first_sample=0,
                 compile_mode="none", scope="block", dynamic="auto"):
    B, C, F0, H, W = context.shape
    s = Sampler(model, batch=B, chunk_size=M, height=H, width=W, context_chunks=F0 // M, chunks=K, steps=steps,
                window=window, cfg_scale=cfg_scale, actions=actions is not None, seed=seed, first_sample=first_sample,
                compile_mode=compile_mode, scope=scope, dynamic=dynamic)
    return s.rollout(context, text, actions, s.noise())


def inputs(model, B, F_, H, W, seed):
    c = model.c
    g = torch.Generator().manual_seed(seed)
    ctx = torch.randn(B, c.c, F_, H, W, generator=g)
    text = torch.randn(B, c.text_len, c.text_dim, generator=g) if c.text_dim > 0 else None
    acts = torch.randn(B, F_ + 16, c.apf, c.action_dim, generator=g) if c.action_dim > 0 else None
    return ctx, text, acts


def report(tag, a, b, tol):
    d = (a - b).abs().max().item()
    ok = d <= tol
    print(f"{'ok' if ok else 'FAIL'} {tag}: max abs diff {d:.3e} (max |x| {b.abs().max().item():.2f}, tol {tol:g})",
          flush=True)
    return ok


# ---------------------------------------------------------------- against the Rust sampler

def write_clip(path, latent, text, actions, clip_id="check-000000"):
    """One Parquet row in our dataset schema (DESIGN.md §4), f32."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    def shape(n):
        return pa.list_(pa.field("item", pa.int32(), nullable=False), n)

    fields = [pa.field("clip_id", pa.string(), False), pa.field("latent", pa.binary(), False),
              pa.field("latent_dtype", pa.string(), False), pa.field("latent_shape", shape(4), False)]
    cols = [[clip_id], [latent.astype("<f4").tobytes()], ["f32"], [list(latent.shape)]]
    if text is not None:
        fields += [pa.field("text_emb", pa.binary(), True), pa.field("text_emb_shape", shape(2), True)]
        cols += [[text.astype("<f4").tobytes()], [list(text.shape)]]
    if actions is not None:
        fields += [pa.field("actions", pa.binary(), True), pa.field("actions_shape", shape(3), True)]
        cols += [[actions.astype("<f4").tobytes()], [list(actions.shape)]]
    fields.append(pa.field("fps", pa.float32(), False))
    cols.append([25.0])
    schema = pa.schema(fields, metadata={"nf.schema_version": "1"})
    pq.write_table(pa.Table.from_arrays([pa.array(col, type=f.type) for col, f in zip(cols, fields)], schema=schema),
                   path)


def wait_for(path, wait_s):
    t0 = time.monotonic()
    while not os.access(path, os.X_OK):
        if time.monotonic() - t0 >= wait_s:
            return False
        time.sleep(min(30.0, max(1.0, wait_s - (time.monotonic() - t0))))
    return True


def check_rust(worker, tmp, cases):
    from safetensors.torch import load_file, save_file
    ok = True
    model = tiny_model(7)  # the full tiny model (MCP included: the checkpoint must fit configs/tiny-cpu.toml)
    wpath = os.path.join(tmp, "W.safetensors")
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, wpath)
    c = model.c
    F_, H, W = 16, 8, 8
    g = torch.Generator().manual_seed(11)
    lat = torch.randn(c.c, F_, H, W, generator=g)
    text = torch.randn(c.text_len, c.text_dim, generator=g)
    acts = torch.randn(F_, c.apf, c.action_dim, generator=g)
    data = os.path.join(tmp, "data")
    os.makedirs(data, exist_ok=True)
    write_clip(os.path.join(data, "clip.parquet"), lat.numpy(), text.numpy(), acts.numpy())
    # the rollout loads the same file, strictly (as torch_ref.py eval does)
    loaded = Model(Cfg(PRESETS["tiny"]))
    missing, unexpected = loaded.load_state_dict(load_file(wpath), strict=False)
    assert not missing and not unexpected, (missing, unexpected)
    loaded.eval().requires_grad_(False)
    for case in cases:
        c0, K, M, steps = case["context_chunks"], case["chunks"], case["chunk_size"], case["steps"]
        out = os.path.join(tmp, f"gen-{case['name']}.safetensors")
        cmd = [worker, "generate", "--config", os.path.join(ROOT, "configs/tiny-cpu.toml"), "--checkpoint", wpath,
               "--data", data, "--clip-index", "0", "--context-chunks", str(c0), "--chunks", str(K), "--chunk-size",
               str(M), "--steps", str(steps), "--mode", "standard", "--out", out]
        if case.get("cfg_scale") is not None:
            cmd += ["--cfg-scale", str(case["cfg_scale"])]
        if case.get("window") is not None:
            cmd += ["--window", str(case["window"])]
        r = subprocess.run(cmd, cwd=tmp, capture_output=True, text=True, timeout=1800)
        if r.returncode != 0:
            print(f"FAIL rust {case['name']}: worker generate exited {r.returncode}\n{r.stderr[-3000:]}", flush=True)
            ok = False
            continue
        got = load_file(out)
        gen, ctx = got["generated"], got["context"]
        context = lat[None, :, :c0 * M]
        ok &= report(f"rust context {case['name']}", ctx, context, 0.0)
        ours = fast_rollout(loaded, context, text[None], acts[None], M=M, K=K, steps=steps,
                            window=case.get("window") or 64, cfg_scale=case.get("cfg_scale"), seed=0, first_sample=0)
        ok &= report(f"rust vs torch_sample {case['name']} {json.dumps(case)}", ours, gen, 1e-4)
        try:
            print("   worker:", json.dumps(json.loads(r.stdout)["counts"]), flush=True)
        except (ValueError, KeyError):
            pass
    return ok


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--compile", action="store_true", help="also the compiled variants (slow on the CPU)")
    ap.add_argument("--worker", default=os.path.join(ROOT, "target/debug/worker"))
    ap.add_argument("--wait-s", type=float, default=0, help="poll this long for the worker binary to appear")
    ap.add_argument("--skip-naive", action="store_true", help="skip the comparison with the naive rollout")
    a = ap.parse_args()
    torch.set_num_threads(max(1, min(4, os.cpu_count() or 1)))
    ok = True
    if not (a.skip_naive and not a.compile):
        cases = [
            dict(name="ctx1", B=1, c0=1, M=2, K=3, steps=4),
            dict(name="ctx2-cfg-window3", B=1, c0=2, M=2, K=3, steps=3, cfg_scale=3.0, window=3),
            dict(name="B2-M1-window2-first5", B=2, c0=3, M=1, K=4, steps=2, window=2, first_sample=5),
            dict(name="video-only-cfg", B=1, c0=1, M=3, K=2, steps=3, cfg_scale=2.0, actions=False),
            dict(name="no-text-window1", B=1, c0=2, M=2, K=3, steps=2, window=1, text=False),
        ]
        for cs in cases:
            model = tiny_model(3, actions=cs.get("actions", True), text=cs.get("text", True))
            ctx, text, acts = inputs(model, cs["B"], cs["c0"] * cs["M"], 8, 6, 5)
            kw = dict(M=cs["M"], K=cs["K"], steps=cs["steps"], window=cs.get("window", 64),
                      cfg_scale=cs.get("cfg_scale"), seed=1, first_sample=cs.get("first_sample", 0))
            fast = fast_rollout(model, ctx, text, acts, **kw)
            if not a.skip_naive:
                with torch.no_grad():
                    ref = naive_rollout(model, ctx, text, acts, **kw)
                ok &= report(f"torch_sample vs naive rollout {cs['name']}", fast, ref, 1e-4)
            if a.compile and cs["name"] in ("ctx1", "ctx2-cfg-window3"):
                for mode, scope, dyn in (("default", "block", "auto"), ("default", "pass", "auto"),
                                         ("default", "block", "static")):
                    got = fast_rollout(model, ctx, text, acts, compile_mode=mode, scope=scope, dynamic=dyn, **kw)
                    ok &= report(f"compiled {mode}:{scope}:{dyn} vs eager {cs['name']}", got, fast, 1e-4)
                    torch._dynamo.reset()
    if wait_for(a.worker, a.wait_s):
        with tempfile.TemporaryDirectory() as tmp:
            ok &= check_rust(a.worker, tmp, [
                dict(name="brief", context_chunks=1, chunks=3, chunk_size=2, steps=4),
                dict(name="cfg-ctx2-window3", context_chunks=2, chunks=3, chunk_size=2, steps=3, cfg_scale=3.0,
                     window=3),
            ])
    else:
        print(f"skipped the Rust comparison: no executable {a.worker} (after {a.wait_s:.0f} s)", flush=True)
    print("all ok" if ok else "FAILED", flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
