"""Make the example block bundled with the package (``studies/data/example_block/``).

Question: none; this is the reproducible recipe of a data file. It writes one
simulated mixed-sensor block (`studies.mixed_block.make_mixed_block`, seed 1:
two WorldView-1 ephemeris images, a SPOT-like Keplerian orbit image, two
IKONOS-like RPC images and an aerial frame camera; 6 GCPs with 0.3 m survey
sigmas, 8 check points, 60 tie points, 0.5 px image noise, 5 % blunders) with
`estimation.triangulation.write_block`: ``block.json`` and the support file of
each image (``*.ephemeris.json``, ``*.orbit.json``, ``*_rpc.txt``,
``*.camera.json``). The vendor (nominal) models carry errors drawn from their
priors; the check points' coordinates are the truth, so the report's check-point
statistics test the adjustment.

Try it: ``sensorgraph triangulate studies/data/example_block/block.json --out tri``.

Run: ``python -m studies.make_example_block [--out DIR]``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from estimation.triangulation import write_block
from studies.mixed_block import make_mixed_block

OUT = Path(__file__).resolve().parent / "data" / "example_block"
SEED = 1


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m studies.make_example_block", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(OUT), help=f"output folder (default {OUT})")
    args = ap.parse_args(argv)
    sc = make_mixed_block(SEED, n_tie=60, n_gcp=6, n_check=8, blunder_rate=0.05)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    root = str(Path(__file__).resolve().parents[1]) + "/"
    for p in write_block(sc.block, out / "block.json"):
        text = p.read_text()
        if root in text:  # provenance (an ephemeris support's `source`) relative to the repository root
            p.write_text(text.replace(root, ""))
        print(p)


if __name__ == "__main__":
    main()
