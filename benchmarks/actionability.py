"""Articulated objects (issue 13): simulated interactions per second per core, a full actionability map of a
10k-point object (target <= 100 ms) and the top-10 proposals at one point (target <= 30 ms), for ``maal`` and
``where2act-critic``.

The object is the demo's ``mw_drawer`` (``static/articulated``). Trials are the recording recipe's
(``affviz.articulated.record``: ``sample_trial`` + a fresh ``ArticulationSim`` per trial, default steps), run in this
process: one core. The models are the bundled weights (``static/models/<name>-pulling.pt``) when present, else
untrained networks of the same shape (the cost is the same). A map is timed from the points (the encoding is not
cached: each run uses a new seed); proposals at a point reuse the map's encoding, as the viewer's click after the
map does ("cold": a new seed, encoding included, is the extra row). ``quick``: a 1000-point object, fewer runs.
"""
from __future__ import annotations

import time

import numpy as np

from affviz.benchmarks import Result, benchmark, timed

OBJECT = "mw_drawer"


def _model(name: str):
    from affviz.models.actionability import create_actionability_model
    from affviz.paths import MODEL_WEIGHTS

    weights = MODEL_WEIGHTS / f"{name}-pulling.pt"
    return create_actionability_model(name, checkpoint=weights if weights.is_file() else None), weights.is_file()


@benchmark("actionability")
def actionability(*, quick: bool = False) -> list[Result]:
    from affviz.articulated.dataset import ArticulatedDataset
    from affviz.articulated.record import sample_trial
    from affviz.articulated.sim import ArticulationSim
    from affviz.paths import STATIC

    ds = ArticulatedDataset(STATIC / "articulated")
    obj, meshes = ds.object(OBJECT), ds.link_meshes(OBJECT)
    results = []
    trials = 2 if quick else 40
    for primitive in ("pulling", "pushing"):
        rates = []
        for rep in range(1 if quick else 3):
            t = time.perf_counter()
            for k in range(trials):
                tr = sample_trial(obj, meshes, primitive, 10_000 + rep * trials + k, seed=0)
                ArticulationSim(obj).interact(tr.point, tr.direction, tr.up, primitive, qpos=tr.qpos,
                                              target_link=tr.target_link)
            rates.append(trials / (time.perf_counter() - t))
        results.append(Result(f"simulate {primitive} ({OBJECT}, 1 core)", "/s", rates,
                              extra={"trials": trials, "move_steps": 300, "settle_steps": 100}))
    n = 1000 if quick else 10000
    xyz, _ = ds.surface(OBJECT, n=n, seed=0)
    repeat = 2 if quick else 15
    for name in ("maal", "where2act-critic"):
        results += _model_rows(name, xyz, repeat)
    return results


def _model_rows(name: str, xyz: np.ndarray, repeat: int) -> list[Result]:
    model, trained = _model(name)
    n = len(xyz)
    seeds = iter(range(1, 10_000))
    model.actionability(xyz, seed=0)    # warm-up: first-call kernels
    maps = timed(lambda: model.actionability(xyz, seed=next(seeds)), repeat=repeat)
    out = [Result(f"{name} map ({n} points)", "ms", maps, target="<= 100 ms (10k points)", extra={"trained": trained})]
    model.actionability(xyz, seed=0)
    rng = np.random.default_rng(0)
    warm = timed(lambda: model.proposals(xyz, int(rng.integers(n)), k=10, seed=0), repeat=repeat, warmup=1)
    out.append(Result(f"{name} top-10 proposals", "ms", warm, target="<= 30 ms",
                      extra={"trained": trained, "encoding": "cached by the map"}))
    cold = timed(lambda: model.proposals(xyz, int(rng.integers(n)), k=10, seed=next(seeds)), repeat=repeat)
    out.append(Result(f"{name} top-10 proposals, cold", "ms", cold, extra={"encoding": "included"}))
    return out
