"""The paper's three-stage evaluation (§IV-B) as pure functions, plus the suite's plots and report.

The paper inspects metrics in three stages and looks at a later stage only for methods that an
earlier stage cannot separate:

    stage 1  episode reward
    stage 2  success rate, road completion
    stage 3  collision rate (lower is better), passed cars per episode

"Clearly better" is made precise here: on a metric, method A is clearly better than method B
when the gap of their means over seeds, in the metric's good direction, is larger than the sum
of their standard deviations over seeds (population std of the per-seed means). Within a stage,
A *dominates* B when A is clearly better on at least one of the stage's metrics and B is clearly
better than A on none of them (so a trade-off, e.g. fewer collisions but fewer passed cars,
eliminates nobody). At each stage every surviving method dominated by another survivor is
eliminated; if that would eliminate everyone (a dominance cycle), nobody is. The survivors of
stage 3 share rank 1; the procedure is then repeated on the remaining methods for the next
rank, and so on.
"""

from __future__ import annotations

import dataclasses
import io
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from asap_jax.io import write_bytes_atomic

METRIC_TITLES = {
    "return": "episode reward",
    "success": "success rate",
    "road_completion": "road completion",
    "collision": "collision rate",
    "passed_cars": "passed cars / episode",
}
METRICS = tuple(METRIC_TITLES)
# (metric, direction): +1 when larger is better.
STAGES: tuple[tuple[tuple[str, int], ...], ...] = (
    (("return", +1),),
    (("success", +1), ("road_completion", +1)),
    (("collision", -1), ("passed_cars", +1)),
)
STAGE_OF_METRIC = {m: i + 1 for i, stage in enumerate(STAGES) for m, _ in stage}


@dataclasses.dataclass(frozen=True)
class Stat:
    """Mean and population standard deviation of per-seed values."""

    mean: float
    std: float

    @classmethod
    def of(cls, values: Sequence[float]) -> Stat:
        v = np.asarray(values, np.float64)
        if v.size == 0 or not np.all(np.isfinite(v)):
            raise ValueError(f"per-seed values must be finite and non-empty, got {list(values)}")
        return cls(float(v.mean()), float(v.std()))


def clearly_better(a: Stat, b: Stat, direction: int) -> bool:
    """Whether ``a`` beats ``b`` by more than the sum of their stds over seeds."""
    return direction * (a.mean - b.mean) > a.std + b.std


def dominates(a: Mapping[str, Stat], b: Mapping[str, Stat], stage: int) -> bool:
    """Whether ``a`` dominates ``b`` on the metrics of ``stage`` (1, 2 or 3)."""
    metrics = STAGES[stage - 1]
    a_wins = any(clearly_better(a[m], b[m], d) for m, d in metrics)
    b_wins = any(clearly_better(b[m], a[m], d) for m, d in metrics)
    return a_wins and not b_wins


@dataclasses.dataclass(frozen=True)
class StageOutcome:
    """One pass of the three-stage procedure over a set of methods.

    Attributes:
        eliminated_at: method → the stage (1–3) that eliminated it, or None for survivors.
        eliminated_by: method → the survivors of that stage that dominated it.
    """

    eliminated_at: dict[str, int | None]
    eliminated_by: dict[str, tuple[str, ...]]

    @property
    def survivors(self) -> tuple[str, ...]:
        return tuple(m for m, s in self.eliminated_at.items() if s is None)


def three_stage(stats: Mapping[str, Mapping[str, Stat]]) -> StageOutcome:
    """Apply the three stages to ``stats`` (method → metric → Stat)."""
    if not stats:
        raise ValueError("three_stage needs at least one method.")
    alive = list(stats)
    eliminated_at: dict[str, int | None] = dict.fromkeys(stats)
    eliminated_by: dict[str, tuple[str, ...]] = {}
    for stage in (1, 2, 3):
        beaten = {
            b: tuple(a for a in alive if a != b and dominates(stats[a], stats[b], stage))
            for b in alive
        }
        out = [b for b in alive if beaten[b]]
        if len(out) == len(alive):  # a dominance cycle: this stage cannot separate them
            continue
        for b in out:
            eliminated_at[b] = stage
            eliminated_by[b] = beaten[b]
        alive = [m for m in alive if m not in out]
    return StageOutcome(eliminated_at, eliminated_by)


@dataclasses.dataclass(frozen=True)
class Ranking:
    """The ranking of a suite.

    Attributes:
        order: (rank, method) best first; tied methods share a rank.
        first_round: the three-stage pass over all methods (drives the dashed curves).
    """

    order: tuple[tuple[int, str], ...]
    first_round: StageOutcome

    def rank_of(self, method: str) -> int:
        return dict((m, r) for r, m in self.order)[method]


def rank(per_seed: Mapping[str, Mapping[str, Sequence[float]]]) -> Ranking:
    """Rank methods by repeated three-stage passes.

    Args:
        per_seed: method → metric (every name in ``METRICS``) → final value of each seed.

    Returns:
        The ranking; within a rank, methods are listed by mean reward.
    """
    stats = {}
    for method, metrics in per_seed.items():
        missing = [m for m in METRICS if m not in metrics]
        if missing:
            raise ValueError(f"method {method!r} lacks the metrics {missing}.")
        stats[method] = {m: Stat.of(metrics[m]) for m in METRICS}
    first = three_stage(stats)
    order, remaining, next_rank = [], dict(stats), 1
    while remaining:
        winners = three_stage(remaining).survivors
        for m in sorted(winners, key=lambda m: -remaining[m]["return"].mean):
            order.append((next_rank, m))
        next_rank += len(winners)
        remaining = {m: s for m, s in remaining.items() if m not in winners}
    return Ranking(tuple(order), first)


# ------------------------------------------------------------------------------------ figures


def plot_suite(
    curves: Mapping[str, list[dict[str, Any]]],
    path: Path,
    *,
    horizon: Mapping[str, int],
    labels: Mapping[str, str] | None = None,
    eliminated_at: Mapping[str, int | None] | None = None,
    title: str | None = None,
) -> None:
    """Eval metrics against simulation steps, mean ± std over seeds (paper Figs. 5, 7, 8).

    As in the paper, a method eliminated at stage k is drawn dashed in the panels of later
    stages.

    Args:
        curves: method → history records (``env_steps`` and ``eval/...`` per chunk; per-seed
            lists for multi-seed runs).
        path: PNG to write.
        horizon: method → simulation steps per decision.
        labels: method → legend label (default: the method names).
        eliminated_at: method → eliminating stage or None (default: nobody is eliminated).
        title: figure title (default: none).
    """
    labels = labels or {}
    eliminated_at = eliminated_at or {}
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(METRICS), figsize=(4.2 * len(METRICS), 3.6))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (name, records) in enumerate(curves.items()):
        rows = [r for r in records if r.get("eval/return") is not None]
        if not rows:
            continue
        steps = np.asarray([r["env_steps"] for r in rows], np.float64) * horizon[name]
        out_stage = eliminated_at.get(name)
        for ax, metric in zip(axes, METRICS, strict=True):
            key = f"eval/{metric}"
            vals = np.asarray(
                [np.atleast_1d(np.asarray(r.get(key), np.float64)) for r in rows], np.float64
            )
            mean, std = np.nanmean(vals, axis=1), np.nanstd(vals, axis=1)
            dashed = out_stage is not None and STAGE_OF_METRIC[metric] > out_stage
            color = colors[i % len(colors)]
            label = labels.get(name, name)
            ax.plot(steps, mean, "--" if dashed else "-", color=color, label=label)
            ax.fill_between(steps, mean - std, mean + std, color=color, alpha=0.15)
    for ax, metric in zip(axes, METRICS, strict=True):
        ax.set_title(f"stage {STAGE_OF_METRIC[metric]}: {METRIC_TITLES[metric]}", fontsize=10)
        ax.set_xlabel("simulation steps per seed")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    png = io.BytesIO()
    fig.savefig(png, format="png", dpi=100)
    plt.close(fig)
    write_bytes_atomic(path, png.getvalue())


# ------------------------------------------------------------------------------------ markdown


def _fmt(stat: Stat, metric: str) -> str:
    digits = 2 if metric in ("return", "passed_cars") else 3
    return f"{stat.mean:.{digits}f} ± {stat.std:.{digits}f}"


def metrics_table(
    per_seed: Mapping[str, Mapping[str, Sequence[float]]],
    labels: Mapping[str, str],
    ranking: Ranking,
) -> str:
    """Markdown table of final metrics (mean ± std over seeds), in rank order."""
    head = ["rank", "method", *(METRIC_TITLES[m] for m in METRICS), "eliminated at"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r, name in ranking.order:
        cells = [str(r), labels[name]]
        cells += [_fmt(Stat.of(per_seed[name][m]), m) for m in METRICS]
        stage = ranking.first_round.eliminated_at[name]
        cells.append("—" if stage is None else f"stage {stage}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def stage_narrative(
    per_seed: Mapping[str, Mapping[str, Sequence[float]]],
    labels: Mapping[str, str],
    ranking: Ranking,
) -> str:
    """What each stage of the first pass decided, as markdown bullet points."""
    first = ranking.first_round
    lines = []
    names = {1: "reward", 2: "success rate, road completion", 3: "collision rate, passed cars"}
    for stage in (1, 2, 3):
        out = [m for m, s in first.eliminated_at.items() if s == stage]
        if out:
            parts = [
                f"{labels[m]} (dominated by {', '.join(labels[w] for w in first.eliminated_by[m])})"
                for m in out
            ]
            lines.append(f"- **Stage {stage}** ({names[stage]}): eliminates {'; '.join(parts)}.")
        else:
            lines.append(f"- **Stage {stage}** ({names[stage]}): separates no method.")
    survivors = ", ".join(labels[m] for m in first.survivors)
    lines.append(f"- **Survivors of stage 3** (rank 1): {survivors}.")
    return "\n".join(lines)


def _load_note(results: Mapping[str, Any], cores: int) -> str:
    load = results.get("max_load_average_1min")
    if load is None:
        return ""
    note = f" Highest 1-minute load average seen between methods: {load:.1f}"
    if load > cores:
        return note + (
            " (above the core count: other jobs shared the cores, so the wall clocks overstate "
            "the budget's cost on an idle machine)."
        )
    return note + "."


def render_report(results: Mapping[str, Any], analysis: str | None = None) -> str:
    """The suite's ``report.md`` from its ``results.json`` payload.

    Args:
        results: the payload written by ``experiments.compare`` (``methods`` with ``label``,
            ``horizon``, ``final_per_seed``, budget and wall-clock fields; ``machine``,
            ``commands``, ``budget``, ``claims``).
        analysis: optional markdown appended as the "Analysis" section.
    """
    methods = results["methods"]
    labels = {m: v["label"] for m, v in methods.items()}
    per_seed = {m: v["final_per_seed"] for m, v in methods.items()}
    ranking = rank(per_seed)
    b = results["budget"]
    machine = results["machine"]
    out = [
        f"# {results['title']}",
        "",
        f"Suite `{results['suite']}`, budget `{b['name']}`: {b['num_seeds']} seeds per method, "
        f"final metrics from {b['final_eval_episodes']} held-out episodes per seed "
        f"(deterministic policies, fresh episode seeds).",
        "",
        "## Ranking (three-stage evaluation)",
        "",
        stage_narrative(per_seed, labels, ranking),
        "",
        metrics_table(per_seed, labels, ranking),
        "",
        f"![learning curves]({results['figure']})",
        "",
        "## The rule",
        "",
        "Stage 1 looks at episode reward, stage 2 at success rate and road completion, stage 3 "
        "at collision rate (lower is better) and passed cars per episode. On a metric, A is "
        "*clearly better* than B when |mean_A − mean_B| in A's favour exceeds std_A + std_B "
        "(population std over seeds of the per-seed final means). A *dominates* B in a stage "
        "when it is clearly better on at least one of the stage's metrics and clearly worse on "
        "none. Each stage eliminates every survivor dominated by another survivor (nobody, if "
        "that would eliminate all). The survivors of stage 3 share rank 1; the procedure is "
        "repeated on the rest for the next ranks. In the figure, a method eliminated at stage "
        "k is dashed in the panels of later stages.",
        "",
        "## Paper claims",
        "",
    ]
    for claim in results.get("claims", []):
        verdict = "reproduced" if claim["holds"] else "**not reproduced**"
        out.append(f"- {claim['claim']}: {verdict} ({claim['evidence']}).")
    out += [
        "",
        "## Budget",
        "",
        b["description"],
        "",
        "| method | sim steps / decision | decisions / seed | sim steps / seed | "
        "gradient updates / seed | wall clock (s) |",
        "|---|---|---|---|---|---|",
    ]
    for v in methods.values():
        out.append(
            f"| {v['label']} | {v['horizon']} | {v['decisions_per_seed']:,} | "
            f"{v['sim_steps_per_seed']:,} | {v['updates_per_seed']:,} | "
            f"{sum(v['wall_clock_s'].values()):.0f} |"
        )
    shared = results.get("shared_wall_clock_s", {})
    if shared:
        out.append("")
        out.append(
            "Shared prior pipeline (demonstrations, recovery, actor and critic pretraining), "
            "wall clock in s: "
            + "; ".join(
                f"{d}: " + ", ".join(f"{k} {v:.0f}" for k, v in t.items())
                for d, t in shared.items()
            )
            + ". Pretraining interactions are not on the x-axis (the curves start at RL)."
        )
    out += [
        "",
        f"Suite wall clock: {results['suite_wall_clock_s']:.0f} s "
        f"({results['suite_wall_clock_s'] / 60:.1f} min).",
        "",
        "## Reproduce",
        "",
        "```",
        *results["commands"],
        "```",
        "",
        f"Machine: {machine['cpu']}, {machine['cores']} cores, jax {machine['jax']} "
        f"({machine['backend']}).{_load_note(results, machine['cores'])}",
    ]
    if analysis:
        out += ["", "## Analysis", "", analysis.strip()]
    return "\n".join(out) + "\n"
