"""Run the out-of-core engine on one LAS/LAZ scan from Python and print what it did.

    python examples/run_scan.py ../shared/data/las/autzen_trim.laz out.laz [--stage sor] [--memory 1GiB]

The default stage, ``none``, passes every point through unchanged (a round trip through the
tile store); ``sor`` drops statistical outliers. The full pipeline is ``stages=("tpdn", "smooth", "punet")``
(the default of ``pcstream run``; the paper's own is ``("tpdn", "punet")``).
"""
from __future__ import annotations

import argparse

from pcstream.engine import run, summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("src", help="input LAS/LAZ")
    parser.add_argument("dst", help="output LAS/LAZ")
    parser.add_argument("--stage", choices=["none", "sor"], default="none")
    parser.add_argument("--memory", default="1GiB", help="budget for the whole job (default 1GiB)")
    args = parser.parse_args()
    report = run(args.src, args.dst, stages=(args.stage,), memory=args.memory, quiet=True)
    print(summary(report))


if __name__ == "__main__":
    main()
