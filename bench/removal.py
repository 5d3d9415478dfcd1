"""Removal against ground truth (issue 19): what `remove --text C` deletes on a synthetic scene of `langsurf synth`.

Each Gaussian belongs to the surface of its nearest ground-truth point (DATA/gt/points.ply) when that lies
within tau (0.05 world units, as bench/ablation.py): an object (gt/scene.json's instances), the floor or the
walls (synth.ground_truth.surface_owners). Per query (every category by default): the share of
each object of that category whose Gaussians are deleted ("removed", acceptance >= 95%), the share kept of
the other objects (the lowest, and which one, and all of them together; acceptance >= 99%), of the floor and
of the walls. With `--instance best` (run by default for a category of two or more objects) one object should
go and the other stay: "removed" is the removed object's share, "kept_same" the other's.

The Gaussians deleted are `remove`'s (field.answer, then query3d.inside_object_hulls); `--margin-sigmas 0
--min-part 0` gives the rule before the grown hull (issue 19's earlier figures).

    PYTHONPATH=. .venv/bin/python bench/removal.py DATA [--ply DATA/stage3.ply] [--text red ...] [--json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from langsurf import field as field_mod
from langsurf import query3d as q3
from langsurf.synth.ground_truth import FLOOR, WALLS, read_points, surface_owners

TAU = 0.05  # world units, as bench/ablation.py


def removal_row(fld: field_mod.Field, owner: np.ndarray, meta: dict, text: str, instance: str | None, margin_sigmas: float, min_part: float) -> dict:
    g = fld.gaussians
    ans = field_mod.answer(fld, text, instance=instance)
    gone = q3.inside_object_hulls(g.means, g.log_scales, ans.mask, margin_sigmas=margin_sigmas, min_part=min_part) if ans.mask.any() else np.zeros(len(g), bool)
    cat = meta["categories"].index(text) if text in meta["categories"] else -1
    same = [o["id"] for o in meta["instances"] if o["category_id"] == cat]
    removed = {o: float(gone[owner == o].mean()) for o in same}
    targets = same if instance is None else [max(removed, key=removed.__getitem__)]
    others = [o["id"] for o in meta["instances"] if o["id"] not in targets]
    kept = {o: float(1 - gone[owner == o].mean()) for o in others}
    worst = min(kept, key=kept.__getitem__)
    row = {
        "text": text, "instance": instance, "selected": int(ans.mask.sum()), "deleted": int(gone.sum()),
        "removed": {str(o): round(removed[o], 4) for o in targets},
        "kept_min": round(kept[worst], 4), "kept_min_object": worst,
        "kept_others": round(float(1 - gone[np.isin(owner, others)].mean()), 4),
        "floor": round(float(1 - gone[owner == FLOOR].mean()), 4), "walls": round(float(1 - gone[owner == WALLS].mean()), 4),
    }
    if instance is not None:
        row["kept_same"] = round(min(kept[o] for o in same if o not in targets), 4)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("data", type=Path)
    parser.add_argument("--ply", type=Path, default=None, help="the Gaussians (default: DATA/stage3.ply, else stage2.ply)")
    parser.add_argument("--text", nargs="+", default=None, help="queries (default: every category of gt/scene.json)")
    parser.add_argument("--margin-sigmas", type=float, default=q3.MARGIN_SIGMAS)
    parser.add_argument("--min-part", type=float, default=q3.MIN_PART)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    meta = json.loads((args.data / "gt" / "scene.json").read_text())
    fld = field_mod.read_field(args.data, args.ply)
    owner = surface_owners(fld.gaussians.means, read_points(args.data), TAU)
    texts = args.text or meta["categories"]
    pairs = [t for t in texts if sum(o["category"] == t for o in meta["instances"]) >= 2]
    jobs = [(t, None) for t in texts] + ([(t, "best") for t in pairs] if "ins" in fld.gaussians.features else [])
    rows = [removal_row(fld, owner, meta, t, i, args.margin_sigmas, args.min_part) for t, i in jobs]
    print(f"{fld.ply}: {len(owner)} Gaussians, near-surface per object {dict(zip(*(a.tolist() for a in np.unique(owner[owner >= 0], return_counts=True))))}, "
          f"floor {int((owner == FLOOR).sum())}, walls {int((owner == WALLS).sum())}; margin {args.margin_sigmas} sigma, min part {args.min_part}")
    print(f"{'text':>8} {'instance':>8} {'selected':>8} {'deleted':>7} {'removed (object: share)':>26} {'kept min (object)':>18} {'kept others':>11} {'floor':>7} {'walls':>7} {'kept same':>9}")
    for r in rows:
        removed = " ".join(f"{o}: {v:.4f}" for o, v in r["removed"].items())
        print(f"{r['text']:>8} {r['instance'] or '-':>8} {r['selected']:>8} {r['deleted']:>7} {removed:>26} {r['kept_min']:>10.4f} ({r['kept_min_object']}) {r['kept_others']:>11.4f}"
              f" {r['floor']:>7.4f} {r['walls']:>7.4f} {r.get('kept_same', float('nan')):>9.4f}")
    if args.json:
        print(json.dumps(rows))


if __name__ == "__main__":
    main()
