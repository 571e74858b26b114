"""Compare two proposal_replay dumps instance by instance (issue 12, a dev tool; not a test module).

    python -m tests.proposal_compare BASE.json NEW.json

BASE must hold the from-nothing rows (`replay --scratch`); prints both totals, the table by the
proposal's start IoU (base, new, from nothing) and the instances whose clicks changed."""

from __future__ import annotations

import json
import sys

from tests.proposal_replay import BINS


def main(argv: list[str]) -> int:
    base, new = (json.load(open(p)) for p in argv[:2])
    new_by = {e["state"]: e for e in new}
    pairs = [(b, new_by[b["state"]]) for b in base if b["state"] in new_by]
    print(f"states {len(pairs)}: base {sum(b['clicks'] for b, _ in pairs)} new {sum(n['clicks'] for _, n in pairs)} clicks")
    print(f"{'start IoU':<12}{'inst':>6}{'base':>7}{'new':>7}{'scratch':>9}")
    for lo, hi in zip(BINS[:-1], BINS[1:]):
        got = [(r, q, s) for b, n in pairs for r, q, s in zip(b["rows"][:-1], n["rows"][:-1], b.get("scratch", b["rows"])[:-1]) if lo <= r["start"] < hi]
        if got:
            print(f"{f'[{lo}, {hi})':<12}{len(got):>6}{sum(r['clicks'] for r, _, _ in got):>7}{sum(q['clicks'] for _, q, _ in got):>7}{sum(s['clicks'] for _, _, s in got):>9}")
    print(f"junk removals base {sum(b['rows'][-1]['junk'] for b, _ in pairs)} new {sum(n['rows'][-1]['junk'] for _, n in pairs)}")
    for b, n in pairs:
        for r, q in zip(b["rows"][:-1], n["rows"][:-1]):
            if r["clicks"] != q["clicks"]:
                print(f"  {b['state']} g{r['g']} {r['points']} pts start {r['start']}: {r['clicks']} {r['signs']} -> {q['clicks']} {q['signs']}  {q['ious'][:6]}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
