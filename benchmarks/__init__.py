"""``affviz bench``: benchmarks run by hand, never in CI. Each prints median and spread over several runs and,
where it compares, the ratio to a baseline measured in the same run.

A benchmark is a function registered with ``@benchmark("name")``; it receives ``quick`` and returns a list of
``Result``s. Installed as ``affviz.benchmarks`` (the folder is ``benchmarks/`` in the repository).
"""
from __future__ import annotations

import importlib
import json
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

MODULES = ("store", "pointnet2", "models", "ports", "evaluation", "editing", "viewer", "actionability", "image2d",
           "highlighter", "scale")
BENCHMARKS: dict[str, Callable[..., list[Result]]] = {}
BY_NAME_ONLY = frozenset({"scale"})   # run only when named: it writes ~4 GB of datasets and runs for long


@dataclass
class Result:
    name: str
    unit: str
    samples: list[float]
    baseline: str | None = None          # name of the Result this one is compared with
    target: str | None = None            # the target, for the reader
    extra: dict = field(default_factory=dict)

    @property
    def median(self) -> float:
        return statistics.median(self.samples)

    def quantile(self, q: float) -> float:
        s = sorted(self.samples)
        return s[min(len(s) - 1, int(round(q * (len(s) - 1))))]

    def summary(self) -> dict:
        d = asdict(self)
        d.pop("samples")
        d.update(runs=len(self.samples), median=self.median, p05=self.quantile(0.05), p95=self.quantile(0.95),
                 min=min(self.samples), max=max(self.samples))
        return d


def benchmark(name: str):
    def register(fn):
        BENCHMARKS[name] = fn
        return fn
    return register


def timed(fn: Callable[[], object], *, repeat: int, warmup: int = 0, scale: float = 1e3) -> list[float]:
    """Wall times of ``repeat`` calls (after ``warmup`` calls), in ms by default."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t) * scale)
    return out


def _load() -> None:
    for m in MODULES:
        importlib.import_module(f"{__name__}.{m}")


def run(names: list[str], *, as_json: bool = False, quick: bool = False) -> int:
    _load()
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown or names == ["--list"]:
        print(f"benchmarks: {', '.join(BENCHMARKS)}", file=sys.stderr)
        return 0 if names == ["--list"] else 2
    results: list[Result] = []
    for name in names or [n for n in BENCHMARKS if n not in BY_NAME_ONLY]:
        print(f"running {name} ...", file=sys.stderr, flush=True)
        results.extend(BENCHMARKS[name](quick=quick))
    by_name = {r.name: r for r in results}
    rows = []
    for r in results:
        row = r.summary()
        if r.baseline in by_name:
            row["ratio_to_baseline"] = r.median / by_name[r.baseline].median
        rows.append(row)
    if as_json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"{'benchmark':<34} {'median':>10} {'p05':>9} {'p95':>9} {'runs':>5}  vs baseline")
    for row in rows:
        ratio = f"{row['ratio_to_baseline']:.2f}x {row['baseline']}" if "ratio_to_baseline" in row else ""
        target = f"  (target {row['target']})" if row["target"] else ""
        print(f"{row['name']:<34} {row['median']:>8.2f}{row['unit']:<2} {row['p05']:>9.2f} {row['p95']:>9.2f} "
              f"{row['runs']:>5}  {ratio}{target}")
    return 0
