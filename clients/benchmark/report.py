"""The generalization benchmark's outputs: a markdown table and a grouped bar chart of a :class:`Table`.

A goal figure ``g`` of 20 episodes is met by ``k`` of ``N`` when ``k >= ceil(g N / 20)``; the paper's
figures are drawn scaled by ``N / 20``.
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
    successes: Mapping[str, Mapping[str, int]]  # method -> variant -> successes out of ``episodes``
    paper: Mapping[str, Mapping[str, int]]  # method -> variant -> successes out of ``paper_episodes``
    paper_episodes: int
    goal_method: str
    goal: Mapping[str, int]  # variant -> successes out of ``paper_episodes``
    errors: Mapping[str, Mapping[str, int]] = field(default_factory=dict)  # crashed episodes per cell
    notes: Sequence[str] = ()

    def needed(self, variant: str) -> int:
        """Successes out of ``episodes`` that meet the goal of ``variant``."""
        return math.ceil(self.goal[variant] * self.episodes / self.paper_episodes - 1e-9)

    def goal_met(self, variant: str) -> bool | None:
        """Whether the goal method met the goal on ``variant`` (None: not evaluated)."""
        row = self.successes.get(self.goal_method, {})
        if variant not in row:
            return None
        return row[variant] >= self.needed(variant)


def _label(table: Table, method: str) -> str:
    return dict(table.methods).get(method, method)


def markdown(table: Table, title: str, description: str) -> str:
    """Results table, the paper's table and the goal check, as one markdown document."""
    header = "| method | " + " | ".join(label for _, label in table.variants) + " |"
    rule = "|---|" + "---|" * len(table.variants)
    lines = [f"# {title}", "", description, "", f"## This run (successes out of {table.episodes})", "", header, rule]
    for method, label in table.methods:
        cells = []
        for variant, _ in table.variants:
            k = table.successes.get(method, {}).get(variant)
            crashed = table.errors.get(method, {}).get(variant, 0)
            cell = "—" if k is None else f"{k}/{table.episodes}"
            cells.append(cell + (f" ({crashed} crashed)" if crashed else ""))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")

    lines += ["", f"## Paper (Sundaresan et al., CoRL 2025; successes out of {table.paper_episodes})", "", header, rule]
    for method, label in table.methods:
        row = table.paper.get(method, {})
        lines.append(
            f"| {label} (paper) | "
            + " | ".join(f"{row[v]}/{table.paper_episodes}" if v in row else "—" for v, _ in table.variants)
            + " |"
        )

    goal_label = _label(table, table.goal_method)
    lines += [
        "",
        f"## Goal: {goal_label} above the best paper figure in every column",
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
    measured = table.successes.get(table.goal_method, {})
    lines.append(
        f"| {goal_label} (this run) | "
        + " | ".join(f"{measured[v]}/{table.episodes}" if v in measured else "not evaluated" for v, _ in table.variants)
        + " |"
    )
    verdicts = {True: "**met**", False: "not met", None: "—"}
    lines.append("| met? | " + " | ".join(verdicts[table.goal_met(v)] for v, _ in table.variants) + " |")
    if table.notes:
        lines += ["", *[f"- {note}" for note in table.notes]]
    return "\n".join(lines) + "\n"


def bar_chart(table: Table, path: str | Path, title: str) -> Path:
    """Grouped bars (x = variants, one bar per method, y = successes out of N) with the paper's
    figures as hollow diamonds on each bar and the goal as a dashed tick on the goal method's bar."""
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
                str(y),
                ha="center",
                va="center" if inside else "bottom",
                fontsize=9,
                color="white" if inside else "black",
                fontweight="bold" if inside else "normal",
                zorder=5,
            )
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
    ax.set_xlabel("Cube variant (training: green cube only)")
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
