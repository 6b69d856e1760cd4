#!/usr/bin/env python3
"""Which code each moving module of a photo-world run reads from a single frame, at every pose.

    PYTHONPATH=build/python /usr/bin/python3 scripts/photo_charts.py RUN [--world W]

A cognitive map reads one chart: a pose's code is the chart's origin moved by the pose (r
moves south, c moves east and h left turns, each by the shift the run's action map gives it),
so code minus pose is one offset for every pose. This script shows each
module's offsets over all poses of one training photograph (every lattice site at every
heading, each frame read alone, as planners read observations) and, for the position
modules, which headings and which sites read each offset. More than one offset means single
frames disagree with the clip's path-integrated codes at the seams between charts.
"""
import argparse
import collections
import sys

import torch

import gcq


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="a run folder of gcq train --data.name photo")
    ap.add_argument("--world", type=int, default=0, help="the training photograph (default 0)")
    args = ap.parse_args()

    model = gcq.load(args.run)
    data = model.config["data"]
    if data["name"] != "photo":
        sys.exit(f"photo_charts.py: {args.run} was trained on data.name {data['name']}, expected photo")
    positions, headings = data["positions"], data["headings"]
    n = model.config["cann"]["n"] * model.config["codebook"]["resolution"]
    env = model.environment()
    env.reset_world(args.world)

    poses, frames = [], []
    for r in range(positions):
        for c in range(positions):
            for h in range(headings):
                env.agent = [r, c, h]
                poses.append((r, c, h))
                frames.append(env.observation())
    codes = model.codes(torch.stack(frames))  # (poses, M)

    # The photo world's actions: stay, north, south, east, west, left, right (docs/datasets.md).
    south, east, left = (model.action_map.displacements()[a] for a in (2, 3, 5))  # (M, 2) each
    for m in range(codes.shape[1]):
        if south[m].any() or east[m].any():
            group = "position"
        elif left[m].any():
            group = "heading"
        else:
            continue  # a static module
        offsets = collections.Counter()
        by_heading = collections.defaultdict(collections.Counter)
        by_site = collections.defaultdict(collections.Counter)
        for (r, c, h), code in zip(poses, codes[:, m].tolist()):
            theta, phi = divmod(code, n)
            moved = r * south[m] + c * east[m] + h * left[m]
            off = ((theta - int(moved[0])) % n, (phi - int(moved[1])) % n)
            offsets[off] += 1
            by_heading[off][h] += 1
            by_site[off][(r, c)] += 1
        total = len(poses)
        parts = ", ".join(f"{o} at {100 * k / total:.0f}%" for o, k in offsets.most_common(4))
        more = f" (+{len(offsets) - 4} more)" if len(offsets) > 4 else ""
        print(f"module {m} ({group}): {len(offsets)} offset{'s' if len(offsets) > 1 else ''}: {parts}{more}")
        if group == "position" and len(offsets) > 1:
            for o, _ in offsets.most_common(4):
                hs = sorted(h for h, k in by_heading[o].items() if k * 2 > positions * positions)
                sites = sorted(rc for rc, k in by_site[o].items() if k * 2 > headings)
                print(f"  {o}: read at most sites for headings {hs}, at most headings for sites (row, col) {sites}")


if __name__ == "__main__":
    main()
