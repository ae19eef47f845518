"""``homer benchmark <name>``: whole experiments of the paper (data, training, evaluation, report).

Unlike ``homer bench`` (performance micro-benchmarks), each benchmark here reproduces a table of
the HoMeR paper and writes markdown, JSON and a chart under ``--out``:

- ``generalization`` (:mod:`homer.clients.benchmark.generalization`): DP (WBC), HoMeR,
  HoMeR-Cond-NoAugs and HoMeR-Cond on the four Cube variants.
"""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    from homer.clients.benchmark import generalization

    parser = subparsers.add_parser(
        "benchmark",
        help="reproduce the paper's experiments (train, evaluate, report)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    benchmarks = parser.add_subparsers(dest="benchmark", metavar="BENCHMARK")
    benchmarks.required = True
    generalization.register_benchmark(benchmarks)
