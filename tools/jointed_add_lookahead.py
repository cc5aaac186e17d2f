"""Add lookahead columns (``ahead<a>.*``) to the rows of a ``distill-jointed`` dataset, so that
rows recorded without them can be refitted with them (``distill-jointed --resume OUT
--lookahead ...``).

Each run's reference is rebuilt from its clip, mirror and start (``runs[i]``: ``clip``,
``mirrored``, ``start_s``); rounds from ``--mocap-from`` on name clips of ``--mocap``
(a folder of motion files), earlier ones built-in clips. The rebuilt targets must equal the
rows' own ``target.q.*`` columns (to float32), or the tool refuses: rows recorded before a
change to the references are rebuilt with that actnet's code (``--src``: its ``src`` folder,
e.g. of a ``git worktree`` at the commit that recorded them).

    .venv/bin/python tools/jointed_add_lookahead.py ROWS.parquet OUT.parquet --lookahead 3,10 \\
        --mocap ../shared/mocap --mocap-from 4 [--src /path/to/old/src]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

#: Run in a separate interpreter (with ``--src`` first on its path): the reference qpos at
#: each row's target and lookahead frames, saved as ``target (N, nq)``, ``ahead (N, A, nq)``.
_FRAMES = r"""
import json, sys
import numpy as np
from actnet.data.store import load_dataset
from actnet.motion.library import load_clip
from actnet.sim.jointed_body import build_jointed
from actnet.sim.joint_space import joint_reference
rows, out, ahead, mocap, mocap_from = sys.argv[1], sys.argv[2], json.loads(sys.argv[3]), sys.argv[4], int(sys.argv[5])
data = load_dataset(rows)
cache, targets, aheads = {}, [], []
for run in data.runs:
    spec = f"{mocap}/{run['clip']}.bvh" if run["round"] >= mocap_from else run["clip"]
    key = (spec, run["mirrored"], run["start_s"])
    if key not in cache:
        clip = load_clip(spec)
        clip = clip.mirror() if run["mirrored"] else clip
        clip = clip.slice(int(round(run["start_s"] * clip.fps))) if run["start_s"] > 0 else clip
        body = build_jointed(clip.rig)
        cache[key] = (joint_reference(clip, body).qpos, round(body.control_dt / float(body.model.opt.timestep)))
    qpos, sub = cache[key]
    last, k = len(qpos) - 1, np.arange(run["rows"])
    targets.append(qpos[np.minimum((k + 1) * sub, last)])
    aheads.append(np.stack([qpos[np.minimum((k + a) * sub, last)] for a in ahead], axis=1))
np.savez(out, target=np.concatenate(targets), ahead=np.concatenate(aheads))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rows", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--lookahead", required=True, help="control steps, comma-separated (e.g. 3,10)")
    ap.add_argument("--mocap", default="../shared/mocap", help="the folder of the motion files the mocap runs name")
    ap.add_argument("--mocap-from", type=int, default=10**9, help="the first round whose runs name motion files (default: none do)")
    ap.add_argument("--src", type=Path, help="the src folder of the actnet whose references the rows were recorded against")
    args = ap.parse_args()

    from actnet.data.proprio import _joints_positive, ahead_features, check_lookahead
    from actnet.data.store import load_dataset, save_dataset

    lookahead = check_lookahead(tuple(int(a) for a in args.lookahead.split(",") if a.strip()))
    data = load_dataset(args.rows)
    if data.spec.lookahead:
        sys.exit(f"{args.rows}: its rows already look ahead {list(data.spec.lookahead)}")
    with tempfile.TemporaryDirectory() as folder:
        frames = Path(folder) / "frames.npz"
        env = os.environ | ({"PYTHONPATH": str(args.src.resolve())} if args.src else {})
        subprocess.run([sys.executable, "-c", _FRAMES, str(args.rows), str(frames), json.dumps(list(lookahead)), args.mocap, str(args.mocap_from)], check=True, env=env)
        got = np.load(frames)
        target, ahead = got["target"], got["ahead"]
    columns = data.spec.feature_columns()
    at = columns.index("target.q.Spine.w")
    gap = np.abs(data.X[:, at : at + target.shape[1] - 7] - _joints_positive(target[:, 7:]).astype(np.float32)).max()
    if gap > 1e-6:
        sys.exit(f"{args.rows}: the rebuilt targets differ from the rows' by up to {gap:.3g}: not the references the rows were recorded against (give --src, --mocap, --mocap-from)")
    end = columns.index("target.root.rot.z") + 1
    X = np.concatenate([data.X[:, :end], ahead_features(target, ahead).astype(np.float32), data.X[:, end:]], axis=1)
    out = dataclasses.replace(data, spec=dataclasses.replace(data.spec, lookahead=lookahead), X=X)
    save_dataset(out, args.out)
    print(f"wrote {args.out}: {len(X):,} rows, {X.shape[1]} observation columns (targets rebuilt to {gap:.1g})")


if __name__ == "__main__":
    main()
