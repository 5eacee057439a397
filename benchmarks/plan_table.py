"""The frames that fit a 24, 40, 80 and 141 GB card at 518 x 392 (VGGT-Omega: 512 x 384, its
patch is 16), per family, setting (original, AVGGT(4)) and memory mode, from each module's
planned peak at 32 and 96 frames (``avggt.planning.frames_that_fit``: bf16 under CUDA
autocast's rules, weights fp32, 1 GB for the CUDA context; each module's peak linear in
frames, the memory the largest of them), with the planned slope at large counts (MB a
frame). Writes OUT.csv / OUT.md.

    python benchmarks/plan_table.py --out benchmarks/results/plan_table
"""

from __future__ import annotations

import argparse
import sys

from avggt.bench import format_table, write_rows
from avggt.planning import frames_that_fit
from avggt.testing import build

CARDS = (24.0, 40.0, 80.0, 141.0)
SIZES = {"vggt_omega": "512x384"}


def modes_of(family: str) -> list[str]:
    """The memory modes the family's stand-in accepts (patch_model refuses the others by name)."""
    import avggt
    from avggt.modes import MEMORY_MODES

    ok = []
    for memory in MEMORY_MODES:
        try:
            avggt.patch_model(build(family, **({"head_depth": 1} if family.startswith("pi3") else {})), memory=memory)
            ok.append(memory)
        except ValueError:
            pass
    return ok


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--families", nargs="+", default=["vggt", "pi3", "vggt_omega", "da3"])
    p.add_argument("--memory", nargs="+", default=None, help="memory modes (default: every mode the family accepts)")
    p.add_argument("--out", default="benchmarks/results/plan_table")
    args = p.parse_args(argv)
    rows = []
    for family in args.families:
        for memory in args.memory or modes_of(family):
            for label, sigma in (("original", None), ("AVGGT(4)", 4)):
                fits, slope, source = frames_that_fit(family, CARDS, sigma, memory, SIZES.get(family, "518x392"))
                row = {"family": family, "setting": label, "memory": memory, "planned MB a frame": round(slope, 1)}
                row.update({f"{b:g} GB": fits[b] for b in CARDS})
                row["model"] = source
                rows.append(row)
                print(format_table([row]).splitlines()[-1], file=sys.stderr, flush=True)
    print(format_table(rows, [c for c in rows[0] if c != "model"]))
    print("\n".join(sorted({f"{r['family']}: {r['model']}" for r in rows})))
    print("wrote " + ", ".join(map(str, write_rows(rows, args.out))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
