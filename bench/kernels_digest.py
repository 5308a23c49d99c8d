#!/usr/bin/env python3
"""The digest of the working tree's CUDA kernel sources, as model/build.rs
computes it (FNV-1a, 64 bits, over the name, a NUL and the bytes of every
model/kernels/*.cu and *.cuh in name order) and embeds it in the binaries:
`nf-kernels-digest:<16 hex digits>`. bench/pack-gpu.sh refuses a binary
that does not hold this one.

    python3 bench/kernels_digest.py [KERNELS_DIR]
"""
import pathlib
import sys


def digest(kernels: pathlib.Path) -> str:
    h = 0xCBF29CE484222325
    for f in sorted(p for p in kernels.iterdir() if p.is_file() and p.suffix in (".cu", ".cuh")):
        for b in f.name.encode() + b"\0" + f.read_bytes():
            h = ((h ^ b) * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return f"nf-kernels-digest:{h:016x}"


if __name__ == "__main__":
    root = pathlib.Path(__file__).resolve().parent.parent
    print(digest(pathlib.Path(sys.argv[1]) if len(sys.argv) > 1 else root / "model" / "kernels"))
