"""``homer benchmark <name>``: whole experiments of the paper (data, training, evaluation, report),
unlike ``homer bench``'s micro-benchmarks; ``generalization`` (the Cube variants) and ``paper`` (the main
table) write markdown, JSON and a chart.
"""

from __future__ import annotations

import argparse

from homer.clients.benchmark import generalization, paper

from homer.config_cli import HelpFormatter


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "benchmark",
        help="reproduce the paper's experiments (train, evaluate, report)",
        description="Reproduce a table of the HoMeR paper: train, evaluate and report.",
        usage="homer benchmark BENCHMARK [options]",
        formatter_class=HelpFormatter,
    )
    benchmarks = parser.add_subparsers(dest="benchmark", metavar="BENCHMARK")
    benchmarks.required = True
    generalization.register_benchmark(benchmarks)
    paper.register_benchmark(benchmarks)
