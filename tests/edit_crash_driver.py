"""Test-only: ``python -m tests.edit_crash_driver DATASET [--seed S]`` runs ``affviz serve DATASET --port 0`` — the
real command, its viser server included — and, from a thread inside it, drives the editor through an endless burst
of brush strokes with the same :class:`affviz.app.edit_controller.EditController` methods the browser's Edit panel calls
(``open``, ``begin_stroke``, ``dab``, ``end_stroke``, ``save``), without a browser (HTTP-free: a browser would be
too slow to make a burst).

Protocol on stdout, one line each, flushed:

- ``op <n> <sample> <affordance> <sha>`` before operation ``n`` is journaled (``sha``: SHA-256 of the float32
  values it will leave),
- ``ack <n>`` once ``end_stroke`` (or ``save``) has returned, i.e. the draft (or the saved edit) is on disk,
- ``save <n>`` before a save and ``op``/``ack`` for it like a stroke (a save leaves the same values),
- ``idle`` once ``--saves`` saves have been acknowledged: the burst stops there, the server keeps running (its
  saves' file rewrites may still be deferred: ``--write-delay`` is passed to ``affviz serve``).

``tests/test_edit_crash.py`` kills this process with SIGKILL in the middle and checks that every acknowledged
operation survived.
"""
from __future__ import annotations

import argparse
import hashlib
import sys
import threading

import numpy as np

KEY = "crash-driver"


def sha(values: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(values, dtype="<f4").tobytes()).hexdigest()[:16]


def drive(app, *, seed: int, saves: int | None = None) -> None:
    from affviz.app.edit_controller import EditController
    from affviz.app.panes import normalise

    ds = app.dataset
    rng = np.random.default_rng(seed)
    ctl = EditController(ds, key=KEY, author="driver")
    channels = [(s.id, a) for s in ds[:4] for a in sorted(s.labels)[:2]]
    n = saved = 0
    out = sys.stdout
    while saves is None or saved < saves:
        sid, aff = channels[rng.integers(len(channels))]
        sample = ds.sample(sid)
        if ctl.dirty:   # leaving a channel with unsaved edits keeps its draft (as a closed browser tab would)
            ctl.close()
        ctl.open(sample, aff, normalise(sample.points)[0])
        (draft,) = ds.drafts(sid, aff, session=KEY) or (None,)
        if draft is not None:  # back on a channel left unsaved: take the draft back (the panel offers it)
            ctl.recover(draft, ds.draft_values(draft))
        for _ in range(int(rng.integers(2, 6))):
            n += 1
            if rng.random() < 0.25 and ctl.dirty:
                print(f"save {n}", file=out, flush=True)
                print(f"op {n} {sid} {aff} {sha(ctl.values)}", file=out, flush=True)
                ctl.save(note=f"op {n}")
                print(f"ack {n}", file=out, flush=True)
                saved += 1
                if saved == saves:
                    break
                continue
            # The stroke is computed first (so its result is known), then replayed through the controller.
            ctl.begin_stroke("brush-set")
            for c in rng.integers(0, sample.num_points, int(rng.integers(3, 9))):
                ctl.dab(int(c), radius=float(rng.uniform(0.03, 0.12)), value=float(rng.choice([0.0, 1.0])),
                        strength=float(rng.uniform(0.5, 1.0)), mode="set")
            print(f"op {n} {sid} {aff} {sha(ctl.values)}", file=out, flush=True)
            ctl.end_stroke()
            print(f"ack {n}", file=out, flush=True)
    print("idle", file=out, flush=True)


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("dataset")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--saves", type=int, default=None, help="stop the burst after this many saves")
    p.add_argument("--write-delay", default=None, help="passed to affviz serve")
    args = p.parse_args()

    import affviz.app.server as server
    from affviz.cli import main as affviz_main

    real_start = server.start_server

    def start_server(app, **kw):  # the real server, then the burst from a thread of the same process
        result = real_start(app, **kw)
        threading.Thread(target=drive, args=(app,), kwargs={"seed": args.seed, "saves": args.saves},
                         name="crash-driver", daemon=True).start()
        return result

    server.start_server = start_server
    delay = ["--write-delay", args.write_delay] if args.write_delay is not None else []
    return affviz_main(["serve", args.dataset, "--port", "0", "--model", "tests.plugin_models:height", *delay])


if __name__ == "__main__":
    sys.exit(main())
