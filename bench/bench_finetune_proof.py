"""The before/after table and the success-versus-episodes plot of ``fkdrl improve`` runs.

Run from the repository root after the ``fkdrl improve`` commands of docs/finetune.md::

    python bench/bench_finetune_proof.py --improve runs/proof/arm4-worn0 runs/proof/arm4-worn1 \\
        --ideal arm4=runs/proof/arm4-ideal.json --plot docs/finetune/success_vs_episodes.png

Reads each improve folder's ``improve.json`` (every round's session on fresh block
placements: success as the runner judged it, true success and the true tool position error
from the mock's simulator) and the ideal-mock demo summaries (``fkdrl demo --json``), and
prints, per improve folder: the shipped-to-worn gap before, the figures after, and the share
of the gap closed, in success and in the mean true tool-position error; then each folder's
rounds against the episodes learnt from. Nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def _ideal(spec: list[str]) -> dict[str, dict[str, float]]:
    out = {}
    for item in spec:
        robot, path = item.split("=", 1)
        s = json.loads(Path(path).read_text())
        out[robot] = {"true_success": float(s["true_success_rate"]),
                      "true_pos_mean_mm": float(s["final_pos_error_true_m"]["mean"]) * 1e3}
    return out


def _closed(before: float | None, after: float | None, ideal: float) -> float | None:
    """The share of the gap from ``before`` to ``ideal`` that ``after`` closed; ``None`` when
    there is no gap or a session measured nothing (it stopped before its first step)."""
    if before is None or after is None or abs(ideal - before) < 1e-12:
        return None
    return (after - before) / (ideal - before)


def _fmt(v: float | None, spec: str) -> str:
    return "-".rjust(int(spec.split(".")[0])) if v is None else format(v, spec)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--improve", nargs="+", type=Path, required=True)
    ap.add_argument("--ideal", nargs="+", default=[], metavar="ROBOT=SUMMARY.json")
    ap.add_argument("--plot", type=Path, default=None)
    args = ap.parse_args()
    ideal = _ideal(args.ideal)
    curves: list[tuple[str, list[int], list[float], list[float | None]]] = []
    per_round: list[str] = []
    print("improve folder          strategy  algo      judge   robot  arm  episodes  true success  "
          "before -> after (ideal)   closed   true pos mean mm before -> after (ideal)   closed")
    for d in args.improve:
        state: dict[str, Any] = json.loads((d / "improve.json").read_text())
        st = state["settings"]
        robot = Path(st["robot"]).stem.removeprefix("builtin:")
        rounds = [r for r in state["rounds"] if r.get("session")]
        if len(rounds) < 2:
            print(f"{d}: fewer than two sessions, skipped")
            continue
        # Episodes learnt from before each session (a session cut short by a safe stop under
        # --go-on-after-stop recorded fewer than --episodes-per-round); a probe session's,
        # recorded before round 0's, count from the first learning on.
        probe = sum(int((r.get("probe") or {}).get("episodes") or 0) for r in state["rounds"])
        before = [0]
        for r in rounds[:-1]:
            before.append(before[-1] + int(r["session"].get("episodes") or 0)
                          + (probe if len(before) == 1 else 0))
        b, a = rounds[0]["session"], rounds[-1]["session"]
        used = before[-1]
        ideal_r = ideal.get(robot, {})
        cs = _closed(b["true_success_rate"], a["true_success_rate"],
                     ideal_r.get("true_success", 1.0))
        ce = _closed(b["true_pos_mean_mm"], a["true_pos_mean_mm"],
                     ideal_r.get("true_pos_mean_mm", 0.0))
        algo = st.get("algo") or "the run's"
        print(f"{d.name:<22}  {st['strategy']:<8}  {algo:<9} {st.get('judge', 'fk'):<6}  "
              f"{robot:<5}  {st['realism_seed']:3d}  "
              f"{used:8d}  {b['true_success_rate'] * 100:5.1f}% -> "
              f"{a['true_success_rate'] * 100:5.1f}% ({ideal_r.get('true_success', 1.0) * 100:5.1f}%)"
              f"  {'-' if cs is None else f'{cs * 100:5.0f}%'}   "
              f"{_fmt(b['true_pos_mean_mm'], '6.2f')} -> {_fmt(a['true_pos_mean_mm'], '6.2f')} "
              f"({ideal_r.get('true_pos_mean_mm', 0.0):5.2f})            "
              f"{'-' if ce is None else f'{ce * 100:5.0f}%'}")
        per_round.append(f"{d.name} " + " | ".join(
            f"{x}: {r['session']['true_success_rate'] * 100:.0f}% "
            f"{_fmt(r['session']['true_pos_mean_mm'], '.2f')} mm"
            for x, r in zip(before, rounds, strict=True)))
        curves.append((f"{robot} arm {st['realism_seed']} ({st['strategy']}, "
                       f"{st.get('algo') or 'fkg-td3'})",
                       before,
                       [r["session"]["true_success_rate"] * 100 for r in rounds],
                       [r["session"]["true_pos_mean_mm"] for r in rounds]))
    print("\nper round (episodes learnt from: true success, mean true tool-position error):")
    for line in per_round:
        print(line)
    if args.plot is not None and curves:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, (ax, ax_e) = plt.subplots(1, 2, figsize=(12, 4.6), dpi=120)
        for label, x, y, err in curves:
            line, = ax.plot(x, y, marker="o", label=label)
            pts = [(a, b) for a, b in zip(x, err, strict=True) if b is not None]
            ax_e.plot([a for a, _ in pts], [b for _, b in pts], marker="o",
                      color=line.get_color(), label=label)
        for robot_name, fig_ideal in ideal.items():
            if "true_pos_mean_mm" in fig_ideal:
                ax_e.axhline(fig_ideal["true_pos_mean_mm"], ls="--", lw=0.8, color="grey")
                ax_e.annotate(f"ideal {robot_name}", (0, fig_ideal["true_pos_mean_mm"]),
                              fontsize=7, color="grey", va="bottom")
        ax.set_xlabel("recorded episodes used for learning")
        ax.set_ylabel("true success on fresh blocks (%)")
        ax.set_ylim(-5, 105)
        ax.grid(alpha=0.3)
        ax.set_title("fkdrl improve on worn mock arms: success")
        ax_e.set_xlabel("recorded episodes used for learning")
        ax_e.set_ylabel("mean true tool-position error (mm)")
        ax_e.set_yscale("log")
        ax_e.grid(alpha=0.3, which="both")
        ax_e.legend(fontsize=7)
        ax_e.set_title("error (dashed: the ideal mock)")
        fig.tight_layout()
        args.plot.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.plot)
        print(f"wrote {args.plot}")


if __name__ == "__main__":
    main()
