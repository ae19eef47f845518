"""The benchmarks' outputs: a markdown table and a grouped bar chart of a :class:`Table`.

A goal figure ``g`` of 20 episodes is met by ``k`` of ``N`` when ``k >= ceil(g N / 20)``; the paper's
figures are drawn scaled by ``N / 20``. With several training seeds a cell shows their mean and
each seed's figure, and the goal is checked on the mean.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path


@dataclass(frozen=True)
class Table:
    """Everything the report shows; ``methods`` / ``variants`` are ``(name, label)`` in display order."""

    methods: Sequence[tuple[str, str]]
    variants: Sequence[tuple[str, str]]
    episodes: int
    successes: Mapping[str, Mapping[str, float]]  # method -> variant -> successes out of ``episodes`` (seeds' mean)
    paper: Mapping[str, Mapping[str, int]]  # method -> variant -> successes out of ``paper_episodes``
    paper_episodes: int
    goal_method: str
    goal: Mapping[str, int]  # variant -> successes out of ``paper_episodes``
    errors: Mapping[str, Mapping[str, int]] = field(default_factory=dict)  # crashed episodes per cell
    notes: Sequence[str] = ()
    per_seed: Mapping[str, Mapping[str, Sequence[int]]] = field(default_factory=dict)  # each training seed's

    def cell(self, method: str, variant: str) -> str | None:
        """``k/N``, with each seed's figure where there are several (``19/20 (18, 20, 19)``); None: not run."""
        k = self.successes.get(method, {}).get(variant)
        if k is None:
            return None
        seeds = self.per_seed.get(method, {}).get(variant, ())
        return f"{count(k)}/{self.episodes}" + (f" ({', '.join(map(str, seeds))})" if len(seeds) > 1 else "")

    def needed(self, variant: str) -> int:
        """Successes out of ``episodes`` that meet the goal of ``variant``."""
        return math.ceil(self.goal[variant] * self.episodes / self.paper_episodes - 1e-9)

    def goal_met(self, variant: str) -> bool | None:
        """Whether the goal method met the goal on ``variant`` (None: not evaluated)."""
        row = self.successes.get(self.goal_method, {})
        if variant not in row:
            return None
        return row[variant] >= self.needed(variant)


def count(k: float) -> str:
    """A success count or a mean of them: ``19``, ``18.7``."""
    return str(round(k)) if float(k).is_integer() else f"{k:.1f}"


def _label(table: Table, method: str) -> str:
    return dict(table.methods).get(method, method)


def _paper(table: Table, method: str, variant: str) -> str:
    row = table.paper.get(method, {})
    return f"{row[variant]}/{table.paper_episodes}" if variant in row else "—"


def _ours(table: Table, method: str, variant: str) -> str:
    crashed = table.errors.get(method, {}).get(variant, 0)
    return (table.cell(method, variant) or "—") + (f" ({crashed} crashed)" if crashed else "")


def markdown(
    table: Table, title: str, description: str, goal_title: str | None = None, paper_beside: bool = False
) -> str:
    """Results table, the paper's figures and the goal check, as one markdown document.

    ``paper_beside``: one table with the paper's column beside each of ours (else a table of its
    own); ``goal_title`` heads the goal section (default: above the best paper figure)."""
    paper_source = "Sundaresan et al., CoRL 2025"
    header = "| method | " + " | ".join(label for _, label in table.variants) + " |"
    rule = "|---|" + "---|" * len(table.variants)
    lines = [f"# {title}", "", description, ""]
    if paper_beside:
        lines += [
            f"## This run (successes out of {table.episodes}) beside the paper ({paper_source}; out of "
            f"{table.paper_episodes})",
            "",
            "| method | " + " | ".join(f"{label} | {label} (paper)" for _, label in table.variants) + " |",
            "|---|" + "---|---|" * len(table.variants),
        ]
        for method, label in table.methods:
            cells = [f"{_ours(table, method, v)} | {_paper(table, method, v)}" for v, _ in table.variants]
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
    else:
        lines += [f"## This run (successes out of {table.episodes})", "", header, rule]
        for method, label in table.methods:
            lines.append(f"| {label} | " + " | ".join(_ours(table, method, v) for v, _ in table.variants) + " |")
        lines += ["", f"## Paper ({paper_source}; successes out of {table.paper_episodes})", "", header, rule]
        for method, label in table.methods:
            lines.append(
                f"| {label} (paper) | " + " | ".join(_paper(table, method, v) for v, _ in table.variants) + " |"
            )

    goal_label = _label(table, table.goal_method)
    lines += [
        "",
        f"## Goal: {goal_title or f'{goal_label} above the best paper figure in every column'}",
        "",
        "| | " + " | ".join(label for _, label in table.variants) + " |",
        rule,
    ]
    lines.append(
        f"| goal (of {table.episodes}) | "
        + " | ".join(
            f"≥ {table.needed(v)}/{table.episodes}"
            + (f" (≥ {table.goal[v]}/{table.paper_episodes})" if table.episodes != table.paper_episodes else "")
            for v, _ in table.variants
        )
        + " |"
    )
    lines.append(
        f"| {goal_label} (this run) | "
        + " | ".join(table.cell(table.goal_method, v) or "not evaluated" for v, _ in table.variants)
        + " |"
    )
    verdicts = {True: "**met**", False: "not met", None: "—"}
    lines.append("| met? | " + " | ".join(verdicts[table.goal_met(v)] for v, _ in table.variants) + " |")
    if table.notes:
        lines += ["", *[f"- {note}" for note in table.notes]]
    return "\n".join(lines) + "\n"


def bar_chart(
    table: Table, path: str | Path, title: str, xlabel: str = "Cube variant (training: green cube only)"
) -> Path:
    """Grouped bars (x = variants, one bar per method, y = successes out of N, the seeds' mean) with
    each seed's figure as a dot where there are several, the paper's figures as hollow diamonds on
    each bar and the goal as a dashed tick on the goal method's bar."""
    import matplotlib  # only where a chart is drawn: it takes a second to import

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.ticker import MaxNLocator

    n_methods, n_variants = len(table.methods), len(table.variants)
    scale = table.episodes / table.paper_episodes
    width = 0.8 / max(1, n_methods)
    colours = plt.get_cmap("tab10").colors
    fig, ax = plt.subplots(figsize=(11, 5.8), dpi=110)
    for i, (method, label) in enumerate(table.methods):
        xs = [j - 0.4 + width * (i + 0.5) for j in range(n_variants)]
        ys = [table.successes.get(method, {}).get(v, 0) for v, _ in table.variants]
        bars = ax.bar(xs, ys, width * 0.92, color=colours[i % len(colours)], label=label, zorder=2)
        for bar, y in zip(bars, ys):  # the count inside tall bars, above short ones (clear of the markers)
            inside = y >= 0.12 * table.episodes
            ax.text(
                bar.get_x() + bar.get_width() / 2,
                y / 2 if inside else y + 0.01 * table.episodes,
                count(y),
                ha="center",
                va="center" if inside else "bottom",
                fontsize=9,
                color="white" if inside else "black",
                fontweight="bold" if inside else "normal",
                zorder=5,
            )
        for x, (v, _) in zip(xs, table.variants):
            seeds = table.per_seed.get(method, {}).get(v, ())
            if len(seeds) > 1:
                ax.scatter([x] * len(seeds), seeds, s=12, color="black", alpha=0.6, zorder=4)
        paper = table.paper.get(method, {})
        px = [x for x, (v, _) in zip(xs, table.variants) if v in paper]
        py = [paper[v] * scale for v, _ in table.variants if v in paper]
        ax.scatter(px, py, marker="D", s=46, facecolors="none", edgecolors="black", linewidths=1.4, zorder=3)
        if method == table.goal_method:
            for x, (v, _) in zip(xs, table.variants):
                ax.plot([x - width / 2, x + width / 2], [table.needed(v)] * 2, "r--", linewidth=1.6, zorder=4)
    ax.set_xticks(range(n_variants), [label for _, label in table.variants])
    ax.set_xlim(-0.5, n_variants - 0.5)
    ax.set_ylim(0, table.episodes * 1.15)
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel(xlabel)
    ax.set_ylabel(f"successes out of {table.episodes}")
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3, zorder=0)
    paper_note = "paper" if scale == 1 else f"paper (scaled ×{scale:g} from /{table.paper_episodes})"
    handles, _ = ax.get_legend_handles_labels()
    handles += [
        Line2D([], [], marker="D", linestyle="none", markerfacecolor="none", markeredgecolor="black", label=paper_note),
        Line2D([], [], color="red", linestyle="--", label=f"goal ({_label(table, table.goal_method)})"),
    ]
    ax.legend(
        handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=min(6, len(handles)), frameon=False
    )
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
