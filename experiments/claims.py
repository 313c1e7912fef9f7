"""The paper's claims about each suite (Figs. 5, 7, 8), checked against a suite's results."""

from __future__ import annotations

from typing import Any

import numpy as np

from experiments import report


def _stat(results: dict, method: str, metric: str) -> report.Stat:
    return report.Stat.of(results[method]["final_per_seed"][metric])


def _gap(results: dict, a: str, b: str, metric: str) -> str:
    sa, sb = _stat(results, a, metric), _stat(results, b, metric)
    la, lb = results[a]["label"], results[b]["label"]
    return f"{la} {sa.mean:.2f} ± {sa.std:.2f} vs {lb} {sb.mean:.2f} ± {sb.std:.2f}"


def _beats(results: dict, a: str, b: str, metric: str = "return") -> bool:
    direction = dict(m for stage in report.STAGES for m in stage)[metric]
    return report.clearly_better(_stat(results, a, metric), _stat(results, b, metric), direction)


def _early_drop(results: dict, method: str, reference: str) -> tuple[bool, str]:
    """Whether ``method``'s mean eval reward dips, in the first half of training, below the
    starting level ``reference`` (a fixed policy) by more than the reference's std."""

    def curve(name):
        rows = [r for r in results[name]["records"] if r.get("eval/return") is not None]
        return [float(np.mean(r["eval/return"])) for r in rows]

    ours, ref = curve(method), curve(reference)
    if not ours or not ref:
        return False, "no evaluation points"
    head = ours[: max(1, len(ours) // 2)]
    level, spread = float(np.mean(ref)), float(np.std(ref))
    low = min(head)
    return (
        low < level - spread,
        f"lowest early eval reward {low:.2f} vs BC {level:.2f} ± {spread:.2f}",
    )


def paper_claims(suite: str, results: dict, ranking: report.Ranking) -> list[dict[str, Any]]:
    """The paper's claims for ``suite``, checked against this run's final metrics."""
    n = len(results)
    out = []

    def claim(text: str, holds: bool, evidence: str) -> None:
        out.append({"claim": text, "holds": bool(holds), "evidence": evidence})

    def rank_text(m):
        return f"{results[m]['label']} rank {ranking.rank_of(m)} of {n}"

    at = ranking.first_round.eliminated_at
    if suite == "main":
        claim("ASAP-RL ranks first", ranking.rank_of("asap_rl") == 1, rank_text("asap_rl"))
        for base in ("ppo", "sac", "spirl"):
            claim(
                f"{results[base]['label']} is clearly below ASAP-RL in reward (stage 1)",
                _beats(results, "asap_rl", base),
                _gap(results, "asap_rl", base, "return"),
            )
        baselines = ("ppo", "sac", "constant_sac", "spirl")
        claim(
            "TaEc-RL is the strongest baseline (ranks at or above PPO, SAC, Constant-SAC, SPiRL)",
            all(ranking.rank_of("taec_rl") <= ranking.rank_of(m) for m in baselines),
            ", ".join(rank_text(m) for m in ("taec_rl", *baselines)),
        )
        claim(
            "TaEc-RL passes fewer cars than ASAP-RL",
            _beats(results, "asap_rl", "taec_rl", "passed_cars"),
            _gap(results, "asap_rl", "taec_rl", "passed_cars"),
        )
        claim(
            "SPiRL is clearly below TaEc-RL in reward",
            _beats(results, "taec_rl", "spirl"),
            _gap(results, "taec_rl", "spirl", "return"),
        )
        claim(
            "Constant-SAC is close to ASAP-RL in reward but loses at stage 2 or 3",
            not _beats(results, "asap_rl", "constant_sac")
            and not _beats(results, "constant_sac", "asap_rl")
            and at["constant_sac"] in (2, 3),
            _gap(results, "asap_rl", "constant_sac", "return")
            + "; Constant-SAC "
            + (
                "not eliminated"
                if at["constant_sac"] is None
                else f"eliminated at stage {at['constant_sac']}"
            ),
        )
        claim(
            "Constant-SAC passes fewer cars than ASAP-RL",
            _beats(results, "asap_rl", "constant_sac", "passed_cars"),
            _gap(results, "asap_rl", "constant_sac", "passed_cars"),
        )
    elif suite == "skill_length":
        last = max(r for r, _ in ranking.order)
        claim("T=10 ranks first", ranking.rank_of("asap_rl_t10") == 1, rank_text("asap_rl_t10"))
        claim("T=1 performs worst", ranking.rank_of("asap_rl_t1") == last, rank_text("asap_rl_t1"))
        for t in ("asap_rl_t5", "asap_rl_t10"):
            claim(
                f"{results[t]['label']} is clearly above T=1 in reward",
                _beats(results, t, "asap_rl_t1"),
                _gap(results, t, "asap_rl_t1", "return"),
            )
        claim(
            "T=20 ranks below T=10",
            ranking.rank_of("asap_rl_t20") > ranking.rank_of("asap_rl_t10"),
            f"{rank_text('asap_rl_t20')}, {rank_text('asap_rl_t10')}",
        )
    elif suite == "priors":
        claim(
            "Initiate Actor + Critic (double initialisation) ranks first",
            ranking.rank_of("asap_rl") == 1,
            rank_text("asap_rl"),
        )
        for other in ("no_prior", "bc", "kl_init_actor"):
            claim(
                f"{results[other]['label']} is clearly below double initialisation in reward",
                _beats(results, "asap_rl", other),
                _gap(results, "asap_rl", other, "return"),
            )
        drop_actor, ev_actor = _early_drop(results, "init_actor", "bc")
        drop_double, ev_double = _early_drop(results, "asap_rl", "bc")
        claim(
            "Initiate Actor drops below the BC level early in RL, double initialisation does not",
            drop_actor and not drop_double,
            f"Initiate Actor: {ev_actor}; double init: {ev_double}",
        )
    return out
