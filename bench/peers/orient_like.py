#!/usr/bin/python3
"""Flip each estimated normal of EST.ply whose sign disagrees with the exact normal of the same
point in GEN.ply (both binary PLY with x y z as double and nx ny nz as float, same points in the
same order, as `specstream normals --in-core` writes them). The benchmark wants normals
estimated from the noisy positions but signed as a scanner's viewpoint would sign them; this
does the signing when `specstream normals --keep-orientation` leaves some opposite.

  orient_like.py EST.ply GEN.ply      (rewrites EST.ply; prints the share it flipped)
"""
import sys

import numpy as np

DT = np.dtype([("p", "<f8", 3), ("n", "<f4", 3)])


def read(path):
    b = open(path, "rb").read()
    i = b.index(b"end_header\n") + len(b"end_header\n")
    head = b[:i].decode("ascii")
    want = ["property double x", "property double y", "property double z",
            "property float nx", "property float ny", "property float nz"]
    props = [l for l in head.splitlines() if l.startswith("property")]
    if props != want or "binary_little_endian" not in head:
        sys.exit(f"orient_like.py: {path}: unexpected PLY layout {props}")
    return b[:i], np.frombuffer(b[i:], dtype=DT).copy()


head, est = read(sys.argv[1])
_, gen = read(sys.argv[2])
if len(est) != len(gen) or not np.array_equal(est["p"], gen["p"]):
    sys.exit("orient_like.py: the two files do not hold the same points in the same order")
flip = np.einsum("ij,ij->i", est["n"].astype(np.float64), gen["n"].astype(np.float64)) < 0
est["n"][flip] *= -1
with open(sys.argv[1], "wb") as f:
    f.write(head)
    f.write(est.tobytes())
print(f"flipped {flip.mean():.6f}")
