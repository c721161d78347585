#!/usr/bin/python3
"""Peer driver for the benchmark in docs/benchmarks/peers.md: Open3D's point-cloud
down-sampling to a target count, on a PLY with normals, written as PLY. Prints the wall time of
the algorithm alone (reading and writing excluded).

  open3d_peer.py voxel IN.ply OUT.ply --target N     # voxel size bisected to N +-1%
  open3d_peer.py uniform IN.ply OUT.ply --target N   # every k-th point, k = round(n / N)

Open3D has no point-cloud smoothing (its filters are down-sampling and outlier removal; MLS-like
smoothing exists only for meshes), so there is no smoothing mode.
Runs with Debian's /usr/bin/python3 (python3-open3d).
"""
import argparse
import math
import sys
import time

import numpy as np
import open3d as o3d


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("algo", choices=["voxel", "uniform"])
    ap.add_argument("input")
    ap.add_argument("output")
    ap.add_argument("--target", type=int, required=True)
    a = ap.parse_args()

    pcd = o3d.io.read_point_cloud(a.input)
    n_in = len(pcd.points)
    if n_in == 0 or not pcd.has_normals():
        sys.exit(f"open3d_peer: {a.input}: no points or no normals")
    param, probes, search = 0.0, 1, 0.0
    if a.algo == "voxel":
        # Geometric bisection on the voxel size; only the run at the chosen size is timed as
        # "algorithm", the whole search is reported separately.
        lo_b, hi_b = pcd.get_min_bound(), pcd.get_max_bound()
        diag = float(np.linalg.norm(hi_b - lo_b))
        lo, hi = diag * 1e-5, diag * 0.1
        best, best_err = None, math.inf
        t0 = time.perf_counter()
        for probes in range(1, 41):
            mid = math.sqrt(lo * hi)
            got = len(pcd.voxel_down_sample(mid).points)
            err = abs(got - a.target) / a.target
            if err < best_err:
                best, best_err, param = mid, err, mid
            if err <= 0.01:
                break
            if got > a.target:
                lo = mid  # larger voxels -> fewer points
            else:
                hi = mid
        search = time.perf_counter() - t0
        t0 = time.perf_counter()
        out = pcd.voxel_down_sample(best)
        seconds = time.perf_counter() - t0
        # Voxel averaging shortens the normals; renormalise (outside the timed call).
        out.normalize_normals()
    else:
        k = max(1, round(n_in / a.target))
        param = k
        t0 = time.perf_counter()
        out = pcd.uniform_down_sample(k)
        seconds = time.perf_counter() - t0
    if not o3d.io.write_point_cloud(a.output, out, write_ascii=False):
        sys.exit(f"open3d_peer: cannot write {a.output}")
    print(f"param {param:.9g} probes {probes} search_seconds {search:.3f}")
    print(f"algo {a.algo} points_in {n_in} points_out {len(out.points)} seconds {seconds:.3f}")


if __name__ == "__main__":
    main()
