"""Point-cloud metrics (accuracy + completion, both directions) vs cloud size, per neighbour search.

    python benchmarks/pointcloud.py                                   # 10k .. 5M points a side
    python benchmarks/pointcloud.py --sizes 10000 50000 --brute-max 50000

Methods: ``kdtree`` (``metrics.point_cloud_metrics``, scipy's cKDTree on all cores), ``brute``
(the same with ``backend="brute"``: every distance, exact) and ``cdist`` (chunked
``torch.cdist``, the search avggt used before the KD-tree). The quadratic methods run only up
to ``--brute-max`` points a side. Clouds: uniform in the unit cube, the second one the first
plus Gaussian noise of ``--noise``, float64.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from avggt import metrics
from avggt.bench import format_table, write_rows


def cdist_metrics(pred: torch.Tensor, gt: torch.Tensor, chunk: int = 4096) -> dict[str, float]:
    """Accuracy and completion through chunked ``torch.cdist`` (the former search)."""

    def nearest(query, points):
        return torch.cat([torch.cdist(query[s : s + chunk], points).min(dim=1).values for s in range(0, len(query), chunk)])

    acc, comp = nearest(pred, gt), nearest(gt, pred)
    return {"acc_mean": acc.mean().item(), "comp_mean": comp.mean().item()}


METHODS = {
    "kdtree": lambda p, g: metrics.point_cloud_metrics(p, g, backend="kdtree"),
    "brute": lambda p, g: metrics.point_cloud_metrics(p, g, backend="brute"),
    "cdist": cdist_metrics,
}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=[10_000, 50_000, 100_000, 500_000, 1_000_000, 2_000_000, 5_000_000])
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    p.add_argument("--brute-max", type=int, default=100_000, help="largest size a side for brute / cdist (default 100k)")
    p.add_argument("--noise", type=float, default=1e-3)
    p.add_argument("--repeats", type=int, default=1, help="timed runs per method and size; the median is shown (default 1)")
    p.add_argument("--out", default="benchmarks/results", help="folder for pointcloud.csv / pointcloud.md")
    args = p.parse_args(argv)

    warm = torch.rand(100, 3, dtype=torch.float64)
    for method in args.methods:  # imports and first-call costs stay out of the table
        METHODS[method](warm, warm)
    rows = []
    for n in args.sizes:
        gen = torch.Generator().manual_seed(n)
        pred = torch.rand(n, 3, generator=gen, dtype=torch.float64)
        gt = pred + args.noise * torch.randn(n, 3, generator=gen, dtype=torch.float64)
        row, answers = {"points a side": n}, {}
        for method in args.methods:
            if method != "kdtree" and n > args.brute_max:
                continue
            times = []
            for _ in range(args.repeats):
                start = time.perf_counter()
                answers[method] = METHODS[method](pred, gt)
                times.append(time.perf_counter() - start)
            row[f"{method} s"] = statistics.median(times)
        first = next(iter(answers.values()))
        row["acc_mean"] = first["acc_mean"]
        # Every method must give the same answer, or its time means nothing.
        row["max rel. diff"] = max(abs(a["acc_mean"] - first["acc_mean"]) / first["acc_mean"] for a in answers.values())
        if "kdtree s" in row:
            for method in ("brute", "cdist"):
                if f"{method} s" in row:
                    row[f"kdtree speedup vs {method}"] = row[f"{method} s"] / row["kdtree s"]
        rows.append(row)
        print(format_table([row]), flush=True)
    print()
    print(format_table(rows, list(dict.fromkeys(k for r in rows for k in r))))
    print("wrote " + ", ".join(map(str, write_rows(rows, f"{args.out}/pointcloud"))))


if __name__ == "__main__":
    main()
