"""Checks that the benchmark's step (torch_bench.forward_fast) is torch_ref.forward_train (the step
`eval` and the former bench ran): same losses and gradients for the same draws, fp32, on the CPU.

    python3 bench/check_torch_bench.py [--flex] [--compile]

Also: the tag-built mask equals torch_ref.block_mask; with --flex, flex_attention with the BlockMask
gives the same losses (forward only on the CPU, where flex_attention has no backward; on the tiny
config only: torch 2.16's CPU flex template fails to build for the no-action one); with --compile, the
compiled (and checkpointed) block gives the same losses and gradients; checkpointing every block and
every second one (`--checkpoint-every 2`) gives them too.
"""
import argparse
import sys

import torch

from torch_ref import PRESETS, Cfg, Obj, Model, block_mask, forward_train, schedules
from torch_bench import Static, allowed, flex_fn, forward_fast, make_block, mark_checkpointed, token_tags


def draws_for(c, st, m, window, history, gen):
    B, F_, H, W = st.B, st.F, st.H, st.W
    d = {"chunk_size": m, "window": window}
    ids = lambda lo=0: torch.randint(lo, 1000, (B, F_), generator=gen)
    g = lambda *s: torch.randn(*s, generator=gen)
    d["video.ids"], d["video.noise"] = ids(), g(B, c.c, F_, H, W)
    if history:
        d["history.ids"], d["history.noise"] = ids(500), g(B, c.c, F_, H, W)
    if c.action_dim > 0:
        d["action.ids"], d["action.noise"] = ids(), g(B, F_, c.apf, c.action_dim)
    for k in range(c.depths):
        d[f"mcp.{k + 1}.ids"], d[f"mcp.{k + 1}.noise"] = ids(), g(B, c.c, F_, H, W)
    return d


def losses(out):
    return [out["video"]] + ([out["action"]] if "action" in out else []) + list(out["mcp"]) + [out["total"]]


def grads(model, out):
    model.zero_grad(set_to_none=True)
    out["total"].backward()
    return {n: p.grad.clone() if p.grad is not None else torch.zeros_like(p) for n, p in model.named_parameters()}


def compare(tag, ref, new, rtol, atol=1e-7):
    lr, ln_ = losses(ref[0]), losses(new[0])
    assert len(lr) == len(ln_), tag
    worst = 0.0
    for a, b in zip(lr, ln_):
        a, b = float(a.detach()), float(b.detach())
        err = abs(a - b) / max(abs(a), 1e-12)
        worst = max(worst, err)
        assert abs(a - b) <= atol + rtol * abs(a), f"{tag}: loss {a!r} vs {b!r}"
    gworst = 0.0
    for n, ga in (ref[1].items() if new[1] is not None else ()):
        gb = new[1][n]
        scale = ga.abs().max().item() + 1e-12
        e = (ga - gb).abs().max().item() / scale
        gworst = max(gworst, e)
        assert e <= max(rtol * 10, 1e-5), f"{tag}: grad {n} rel err {e}"
    gs = f"grad {gworst:.2e}" if new[1] is not None else "(forward only)"
    print(f"ok {tag}: losses {[round(float(x.detach()), 6) for x in lr]} max rel err loss {worst:.2e} {gs}")


def flex_grads(model, obj, st, batch, d, block):
    if st.mask.kv_indices.device.type == "cpu":
        with torch.no_grad():
            return forward_fast(model, obj, st, batch, d, block), None
    out = forward_fast(model, obj, st, batch, d, block)
    return out, grads(model, out)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--flex", action="store_true")
    ap.add_argument("--compile", action="store_true")
    ap.add_argument("--device", default="cpu", help="cpu or cuda (fp32, TF32 off)")
    a = ap.parse_args()
    dev = torch.device(a.device)
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    torch.manual_seed(0)
    # the mask from token tags is torch_ref.block_mask
    for F_, hw, apf, m, win in [(4, 6, 2, 1, 64), (6, 4, 0, 2, 1), (5, 3, 3, 4, 2), (8, 120, 16, 2, 64)]:
        blk, noisy = token_tags(F_, hw, apf, m, "cpu")
        dense = allowed(blk[:, None], blk[None, :], noisy[:, None], noisy[None, :], win)
        assert torch.equal(dense, block_mask(F_, hw, apf, m, win, "cpu")), (F_, hw, apf, m, win)
    print("ok masks")

    tiny = dict(PRESETS["tiny"])
    bare = dict(tiny, action_dim=0, text_dim=0, depths=2, fusion_layers=[1, 3])
    obj = Obj({})
    sched = schedules(obj)
    B, F_, H, W = 2, 6, 8, 6
    for name, p, flex in (("tiny", tiny, a.flex), ("tiny-no-action-no-text", bare, False)):
        c = Cfg(p)
        torch.manual_seed(1)
        model = Model(c).to(dev)
        gen = torch.Generator().manual_seed(2)
        batch = {"latents": torch.randn(B, c.c, F_, H, W, generator=gen)}
        if c.text_dim > 0:
            batch["text"] = torch.randn(B, c.text_len, c.text_dim, generator=gen)
        if c.action_dim > 0:
            batch["actions"] = torch.randn(B, F_, c.apf, c.action_dim, generator=gen)
        batch = {k: v.to(dev) for k, v in batch.items()}
        for m in (1, 2, 4):
            for history in (False, True):
                for window in (64, 1):
                    st = Static(c, obj, B, F_, H, W, m, window, dev, "sdpa", torch.float32)
                    d = draws_for(c, st, m, window, history, gen)
                    # forward_train indexes its f64 tables with the ids on the host; the noise is on the device
                    d = {k: v.to(dev) if k.endswith(".noise") else v for k, v in d.items()}
                    d_dev = {k: v.to(dev) if torch.is_tensor(v) else v for k, v in d.items()}
                    ref_out = forward_train(model, obj, batch, d, sched)
                    ref = (ref_out, grads(model, ref_out))
                    new_out = forward_fast(model, obj, st, batch, d_dev, make_block(st, None, False))
                    new = (new_out, grads(model, new_out))
                    tag = f"{name} M={m} history={history} window={window}"
                    compare(tag + " fast==forward_train", ref, new, 1e-6)
                    if m == 2 and window == 64:
                        new_out = forward_fast(model, obj, st, batch, d_dev, make_block(st, None, True))
                        compare(tag + " checkpoint", ref, (new_out, grads(model, new_out)), 1e-6)
                        # every second block of each stack (--checkpoint-every 2), then the marks cleared
                        mark_checkpointed(model, 2)
                        new_out = forward_fast(model, obj, st, batch, d_dev, make_block(st, None, 2))
                        compare(tag + " checkpoint every 2", ref, (new_out, grads(model, new_out)), 1e-6)
                        mark_checkpointed(model, 1)
                    if flex and m == 2:
                        # flex_attention has no backward on the CPU: the losses only there
                        stf = Static(c, obj, B, F_, H, W, m, window, dev, "flex", torch.float32)
                        fg = flex_grads(model, obj, stf, batch, d_dev, make_block(stf, flex_fn(True), False))
                        compare(tag + " flex", ref, fg, 2e-5)
                    if a.compile and m == 2 and window == 64 and history:
                        for ck in (False, True):
                            blk = torch.compile(make_block(st, None, ck))
                            new_out = forward_fast(model, obj, st, batch, d_dev, blk)
                            compare(tag + f" compiled block ckpt={ck}", ref, (new_out, grads(model, new_out)), 2e-5)
                            if flex:
                                blk = torch.compile(make_block(stf, flex_fn(False), ck))
                                compare(tag + f" compiled block flex ckpt={ck}", ref,
                                        flex_grads(model, obj, stf, batch, d_dev, blk), 2e-5)
                        torch._dynamo.reset()
    print("all ok")


if __name__ == "__main__":
    sys.exit(main())
