#!/usr/bin/env python3
"""Write Next Forcing latent shards with pyarrow (schema version 1).

One Parquet row = one clip:

    clip_id         string
    latent          binary   raw little-endian latents, [C, F, H, W] row-major
    latent_dtype    string   "f32" | "f16" | "bf16"
    latent_shape    fixed_size_list<int32, 4>   [C, F, H, W]
    text_emb        binary   optional: f32 little-endian [L, D]
    text_emb_shape  fixed_size_list<int32, 2>   [L, D]
    actions         binary   optional: f32 little-endian [F, A, action_dim]
    actions_shape   fixed_size_list<int32, 3>   [F, A, action_dim]
    fps             float32

plus the file metadata key nf.schema_version = "1". Row groups are the unit
the reader shards and shuffles; cut them by bytes (tens of MiB), never near
2 GiB. Dictionary encoding and statistics are pointless for the blobs: turn
them off there.

Use `write_shard` from your own code (it takes numpy arrays), or run this file
to write a deterministic demo set:

    pip install pyarrow numpy
    python3 write_shards.py --out data/demo --clips 64 --files 2 --dtype bf16
    dataset inspect data/demo
"""

import argparse
import os

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

SCHEMA = pa.schema(
    [
        ("clip_id", pa.string()),
        ("latent", pa.binary()),
        ("latent_dtype", pa.string()),
        ("latent_shape", pa.list_(pa.int32(), 4)),
        ("text_emb", pa.binary()),
        ("text_emb_shape", pa.list_(pa.int32(), 2)),
        ("actions", pa.binary()),
        ("actions_shape", pa.list_(pa.int32(), 3)),
        ("fps", pa.float32()),
    ],
    metadata={b"nf.schema_version": b"1"},
)
BLOBS = ["latent", "text_emb", "actions"]
SMALL = ["clip_id", "latent_dtype", "fps"]


def to_bf16_bits(x):
    """float32 array -> uint16 bfloat16 bits (round to nearest even)."""
    u = np.ascontiguousarray(x, dtype=np.float32).view(np.uint32)
    return ((u + 0x7FFF + ((u >> 16) & 1)) >> 16).astype(np.uint16)


def latent_bytes(latent, dtype):
    """[C, F, H, W] array -> little-endian bytes of `dtype` ("f32", "f16", "bf16")."""
    if dtype == "f32":
        return np.ascontiguousarray(latent, dtype="<f4").tobytes()
    if dtype == "f16":
        return np.ascontiguousarray(latent, dtype="<f2").tobytes()
    if dtype == "bf16":
        return to_bf16_bits(latent).astype("<u2").tobytes()
    raise ValueError(f"unknown dtype {dtype}")


def clip_row(clip_id, latent, dtype="f32", text=None, actions=None, fps=12.0):
    """One row. latent: [C, F, H, W]; text: [L, D] or None; actions: [F, A, dim] or None."""
    assert latent.ndim == 4, "latent must be [C, F, H, W]"
    row = {
        "clip_id": clip_id,
        "latent": latent_bytes(latent, dtype),
        "latent_dtype": dtype,
        "latent_shape": list(latent.shape),
        "text_emb": None,
        "text_emb_shape": None,
        "actions": None,
        "actions_shape": None,
        "fps": float(fps),
    }
    if text is not None:
        assert text.ndim == 2, "text must be [L, D]"
        row["text_emb"] = np.ascontiguousarray(text, dtype="<f4").tobytes()
        row["text_emb_shape"] = list(text.shape)
    if actions is not None:
        assert actions.ndim == 3 and actions.shape[0] == latent.shape[1], "actions must be [F, A, dim] with the latent F"
        row["actions"] = np.ascontiguousarray(actions, dtype="<f4").tobytes()
        row["actions_shape"] = list(actions.shape)
    return row


def write_shard(path, rows, row_group_bytes=64 << 20, compression="none"):
    """Writes rows (from clip_row) to `path`, cutting row groups by blob bytes."""
    writer = pq.ParquetWriter(
        path,
        SCHEMA,
        compression=compression,
        use_dictionary=SMALL,
        write_statistics=SMALL,
    )
    group, size = [], 0
    for row in rows:
        n = sum(len(row[b]) for b in BLOBS if row[b] is not None)
        if group and size + n > row_group_bytes:
            writer.write_table(pa.Table.from_pylist(group, schema=SCHEMA))
            group, size = [], 0
        group.append(row)
        size += n
    if group:
        writer.write_table(pa.Table.from_pylist(group, schema=SCHEMA))
    writer.close()


def demo_clip(n, c, f, h, w, text_len, text_dim, a, adim):
    """Deterministic demo values: latent element i of clip n is n + i * 1e-5."""
    latent = (n + np.arange(c * f * h * w, dtype=np.float64) * 1e-5).astype(np.float32).reshape(c, f, h, w)
    text = (n + np.arange(text_len * text_dim) * 1e-3).astype(np.float32).reshape(text_len, text_dim)
    actions = (-n - np.arange(f * a * adim) * 1e-3).astype(np.float32).reshape(f, a, adim)
    return latent, text, actions


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--clips", type=int, default=16)
    p.add_argument("--files", type=int, default=2)
    p.add_argument("--channels", type=int, default=4)
    p.add_argument("--frames", type=int, default=12)
    p.add_argument("--height", type=int, default=8)
    p.add_argument("--width", type=int, default=8)
    p.add_argument("--text", type=int, nargs=2, default=[4, 16], metavar=("L", "D"), help="0 0 = no text")
    p.add_argument("--actions", type=int, nargs=2, default=[2, 4], metavar=("A", "DIM"), help="0 0 = no actions")
    p.add_argument("--dtype", choices=["f32", "f16", "bf16"], default="f32")
    p.add_argument("--fps", type=float, default=12.0)
    p.add_argument("--row-group-bytes", type=int, default=64 << 20)
    p.add_argument("--compression", default="none", choices=["none", "zstd", "snappy"])
    args = p.parse_args()
    os.makedirs(args.out, exist_ok=True)
    per_file = -(-args.clips // args.files)
    for k in range(args.files):
        rows = []
        for n in range(k * per_file, min(args.clips, (k + 1) * per_file)):
            latent, text, actions = demo_clip(
                n, args.channels, args.frames, args.height, args.width, *args.text, *args.actions
            )
            rows.append(
                clip_row(
                    f"clip-{n:05d}",
                    latent,
                    args.dtype,
                    text if args.text[1] > 0 else None,
                    actions if args.actions[1] > 0 else None,
                    args.fps,
                )
            )
        write_shard(os.path.join(args.out, f"pyarrow-{k:03d}.parquet"), rows, args.row_group_bytes, args.compression)
    print(f"wrote {args.clips} clips into {args.files} shards in {args.out}")


if __name__ == "__main__":
    main()
