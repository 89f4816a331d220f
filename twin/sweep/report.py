"""The campaign's picture: success rate (with its interval) and steps against wire count, per controller."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from twin.sweep.results import _succeeded, read_results, wilson

def plot_report(out_dir: Path | str, output: Path | str) -> Path:
    """Success rate (with its interval) and steps against wire count, per controller."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_results(Path(out_dir) / "results.csv")
    if not rows:
        raise ValueError(f"{out_dir}: no results.csv with rows; run 'twin sweep SPEC -o {out_dir}' first")
    by_ctrl: dict[str, dict[int, list[dict]]] = {}
    for r in rows:
        by_ctrl.setdefault(r["controller"], {}).setdefault(int(r["wires"]), []).append(r)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2))
    for ctrl, per in sorted(by_ctrl.items()):  # families pooled per wire count
        ws = sorted(per)
        wins = [sum(map(_succeeded, per[w])) for w in ws]
        rate = np.array([k / len(per[w]) for k, w in zip(wins, ws)])
        ci = np.array([wilson(k, len(per[w])) for k, w in zip(wins, ws)])
        line = a1.errorbar(ws, 100 * rate, yerr=100 * np.abs(ci.T - rate), marker="o", capsize=3, label=ctrl)
        steps = [[float(r["steps"]) for r in per[w] if _succeeded(r)] for w in ws]
        med = [np.median(x) if x else np.nan for x in steps]
        lo = [np.percentile(x, 10) if x else np.nan for x in steps]
        hi = [np.percentile(x, 90) if x else np.nan for x in steps]
        a2.plot(ws, med, marker="o", color=line[0].get_color(), label=ctrl)
        a2.fill_between(ws, lo, hi, color=line[0].get_color(), alpha=0.15)
    a1.set(xlabel="wires", ylabel="success (%)", ylim=(-5, 105), title="success rate, 95 % Wilson interval")
    a2.set(xlabel="wires", ylabel="steps to success", title="steps of the successful cases (median, p10-p90)")
    from matplotlib.ticker import MaxNLocator

    for a in (a1, a2):
        a.xaxis.set_major_locator(MaxNLocator(integer=True))
        a.grid(alpha=0.3)
        a.legend(loc="best", fontsize=8)
    fig.tight_layout()
    output = Path(output)
    fig.savefig(output, dpi=120)
    plt.close(fig)
    return output
