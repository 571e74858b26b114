"""The report of `partslip simulate`: its JSON result (clicks per shape, by store size, the
store-size trend) and the tables it prints; apart from the labeling loop in app.commands.simulate."""

from __future__ import annotations

import statistics

import numpy as np


def summary(rows: list[dict], category: str, spec: str, orders: int, pick: str, annotator: str) -> dict:
    """The result `partslip simulate --json` writes: one row per labeling (`rows`, each with its
    "order"), and what they add up to."""
    from app.commands.simulate_region import instance_buckets

    result = {
        "category": category,
        "detector": spec,
        "orders": orders,
        "pick": pick,
        "total_clicks": [sum(r["clicks"] for r in rows if r["order"] == k) for k in range(orders)],
        "shapes": rows,
        "mean_clicks": round(statistics.mean(r["clicks"] for r in rows), 2),
        "mean_scratch_clicks": round(statistics.mean(r["scratch_clicks"] for r in rows), 2),
        "by_store_size": by_store_size(rows),
        "trend": trend(rows),
        "annotator": annotator,
    }
    if annotator == "region":
        result["per_instance"] = instance_buckets(rows)
    return result


def print_tables(result: dict, rows: list[dict]) -> None:
    """Print `summary`'s tables: per shape (one order only), by store size, the trend, the means
    and, for region clicks, per part instance."""
    from app.commands.simulate_region import print_instance_buckets

    orders, category, spec, annotator = result["orders"], result["category"], result["detector"], result["annotator"]
    if orders == 1:
        print(f"{'shape':<24}{'clicks':>8}{'from nothing':>14}{'instances':>11}{'start mIoU':>12}")
        for r in rows:
            print(f"{r['id']:<24}{r['clicks']:>8}{r['scratch_clicks']:>14}{r['instances']:>11}{r['start_miou']:>12.3f}")
    print(f"{'shapes in store':<16}{'clicks':>8}{'from nothing':>14}{'saved':>8}{'start mIoU':>12}   ({orders} orders)")
    for b in result["by_store_size"]:
        print(f"{b['stored']:<16}{b['clicks']:>8.1f}{b['scratch_clicks']:>14.1f}{b['saved']:>8.0%}{b['start_miou']:>12.3f}")
    t = result["trend"]
    if t is not None:
        print(
            f"same shape, store of 1+ shapes: {t['clicks_per_doubling']:+.1f} clicks (se {t['se']:.1f}) each time the store"
            f" doubles, {t['share_of_from_nothing']:+.1%} of from-nothing clicks ({t['labelings']} labelings, {t['shapes']} shapes)"
        )
    print(
        f"mean clicks {result['mean_clicks']:.1f} over {len(rows)} labelings ({category}, {spec});"
        f" {result['mean_scratch_clicks']:.1f} labeling each from nothing"
    )
    if annotator == "region":
        print_instance_buckets(result["per_instance"])


def bucket_start(stored: int) -> int:
    """The smallest store size of `by_store_size`'s bucket holding `stored`: 0, 1, 2, 4, 8, ..."""
    return stored if stored < 2 else 1 << (stored.bit_length() - 1)


def by_store_size(rows: list[dict]) -> list[dict]:
    """Mean clicks of the shapes labeled with k shapes already in the store, k = 0, 1, 2-3, 4-7, ...

    Buckets double in width so each holds enough labelings to average out which shapes they were.
    "saved" is 1 - clicks / from-nothing clicks over the bucket's shapes."""
    out = []
    top = max(r["stored"] for r in rows)
    for lo in sorted({bucket_start(r["stored"]) for r in rows}):
        hi = min(2 * lo - 1, top) if lo > 1 else lo
        got = [r for r in rows if bucket_start(r["stored"]) == lo]
        clicks = statistics.mean(r["clicks"] for r in got)
        scratch = statistics.mean(r["scratch_clicks"] for r in got)
        out.append(
            {
                "stored": f"{lo}" if hi == lo else f"{lo}-{hi}",
                "labelings": len(got),
                "clicks": round(clicks, 2),
                "scratch_clicks": round(scratch, 2),
                "saved": round(1 - clicks / scratch, 4) if scratch else 0.0,
                "start_miou": round(statistics.mean(r["start_miou"] for r in got), 4),
            }
        )
    return out


def trend(rows: list[dict]) -> dict | None:
    """How a shape's clicks change each time the store doubles, the shape held fixed.

    A least-squares slope of clicks on log2(1 + shapes stored) within each shape (shape fixed
    effects: each shape's own mean is taken out), over labelings with at least one stored shape,
    so it says whether a bigger store helps, not merely whether any prompt beats none; its
    standard error is the textbook one. Needs shapes labeled at several store sizes (--orders 2+);
    None otherwise."""
    rows = [r for r in rows if r["stored"] >= 1]
    ids = sorted({r["id"] for r in rows})
    if len(rows) <= len(ids) + 1:
        return None
    shape = np.array([ids.index(r["id"]) for r in rows])
    y = np.array([r["clicks"] for r in rows], np.float64)
    x = np.log2(1 + np.array([r["stored"] for r in rows], np.float64))
    count = np.bincount(shape)
    y = y - (np.bincount(shape, y) / count)[shape]
    x = x - (np.bincount(shape, x) / count)[shape]
    if x @ x == 0:
        return None
    slope = float(x @ y / (x @ x))
    residual = y - slope * x
    se = float(np.sqrt(residual @ residual / (len(rows) - len(ids) - 1) / (x @ x)))
    scratch = statistics.mean(r["scratch_clicks"] for r in rows)
    return {
        "clicks_per_doubling": round(slope, 3),
        "se": round(se, 3),
        "share_of_from_nothing": round(slope / scratch, 4) if scratch else 0.0,
        "labelings": len(rows),
        "shapes": len(ids),
    }
