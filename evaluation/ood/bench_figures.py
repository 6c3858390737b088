"""The OOD benchmark's figures: c_v's ROC per family, and the threshold sweep's trade-off."""
from __future__ import annotations

from pathlib import Path
from typing import Any

from rpf.evaluation.figures import save_figure
from rpf.evaluation.ood import stats as st
from rpf.highway import render

plt = render.plt
IN_DIST = "in_distribution"


def bench_figures(out: Path, res: dict[tuple[str, str], list[dict[str, Any]]], rows: list[dict[str, Any]],
                  families: list[str], c_v_safe: float) -> list[Path]:
    """roc.png: per family, the ROC of RPF greedy's per-step c_v of the chosen action (novel
    against in distribution); sweep.png: per family, the safe policy's collision rate against
    the in-distribution fallback share, one point per threshold."""
    made = []
    novel = [f for f in families if f != IN_DIST]
    fig, ax = plt.subplots(figsize=(5, 5))
    for f in novel:
        pos = [v for r in res[(f, "rpf_greedy")] for v in st.before(r["cv_chosen"], r["first_conflict"])]
        neg = [v for r in res[(IN_DIST, "rpf_greedy")] for v in r["cv_chosen"]]
        fpr, tpr = st.roc_curve(pos, neg)
        ax.plot(fpr, tpr, label=f"{f} (AUROC {st.auroc(pos, neg):.2f})")
    ax.plot([0, 1], [0, 1], color="grey", lw=0.6, ls=":")
    ax.set_xlabel("in-distribution steps flagged")
    ax.set_ylabel("novel steps flagged")
    ax.set_title("c_v of the chosen action as a detector (RPF greedy)", fontsize=9)
    ax.legend(fontsize=7)
    made.append(save_figure(fig, out / "roc.png", dpi=130))
    by = {(r["family"], r["policy"]): r for r in rows}
    safe = sorted({p for _, p in by if p == "rpf_safe" or p.startswith("rpf_safe@")},
                  key=lambda p: by[(IN_DIST, p)]["c_v_safe"])
    fig, ax = plt.subplots(figsize=(6, 4))
    for f in novel:
        pts = [(by[(IN_DIST, p)]["fallback_share"], by[(f, p)]["collision_rate"], by[(f, p)]["c_v_safe"]) for p in safe]
        ax.plot([x for x, _, _ in pts], [y for _, y, _ in pts], marker="o", label=f)
        for x, y, t in pts:
            ax.annotate(f"{t:g}", (x, y), fontsize=6, textcoords="offset points", xytext=(3, 3))
        greedy = by[(f, "rpf_greedy")]["collision_rate"]
        ax.axhline(greedy, ls=":", lw=0.6, color=ax.lines[-1].get_color())
    ax.set_xlabel("in-distribution fallback share (the threshold's cost)")
    ax.set_ylabel("collision or off-road rate")
    ax.set_title(f"safe policy over thresholds (calibrated {c_v_safe:g}; dotted: greedy)", fontsize=9)
    ax.legend(fontsize=7)
    made.append(save_figure(fig, out / "sweep.png", dpi=130))
    return made

