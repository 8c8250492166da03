"""What ``pirl evaluate`` shows: the rich table of every member's and the ensemble's numbers
(:func:`print_evaluation`) and the ensemble's calibration figure (:func:`plot_calibration`).
The numbers themselves are computed in :mod:`pirl_cli.jobs.evaluate`."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_calibration(path: Path, cal: dict, K: int) -> Path:
    """Nominal against observed coverage of the ensemble's bands (the policy set)."""
    from matplotlib.figure import Figure

    from pirl_cli.plots import save_figure

    fig = Figure(figsize=(4.6, 4.2))
    ax = fig.add_subplot(1, 1, 1)
    ax.plot([0, 1], [0, 1], color="grey", ls="--", lw=1, label="calibrated")
    ax.plot(cal["levels"], cal["coverage"], "o-", label=f"mean ± t·s/√{K}")
    ax.plot([cal["band_nominal"]], [cal["band_coverage"]], "s", color="C3",
            label=f"[min, max] of {K} members")
    ax.set_xlabel("nominal coverage")
    ax.set_ylabel("fraction of states with Psi* inside")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_title(f"ensemble calibration ({cal['points']} states)")
    ax.legend(fontsize=8, loc="upper left")
    return save_figure(fig, path)


def print_evaluation(result: dict, width: int | None = None) -> None:
    """A rich table: one column per member, then the ensemble (its critic the members' mean,
    its policy greedy on their mean Q); where the terminal (``width``, None: the console's) is
    too narrow for a column per member, the members' median, min and max instead."""
    from rich.console import Console
    from rich.table import Table

    members = result.get("members") or [result]
    ens = result.get("ensemble")
    cs, ps = result["critic_set"]["name"], result["policy_set"]["name"]
    table = Table(title=f"pirl evaluate: {result['system']} ({result['problem']}), "
                        f"tau={result['tau']}, {result['integrator']}; critic set {cs} (MC "
                        f"{result['paths']} paths), policy set {ps} (MC "
                        f"{result['paths_policy']} paths)")
    scored, total = result["critic_set_scored_states"], result["critic_set_states"]
    cols = [("critic mean", "critic_mean", "{:.4f}"),
            ("policy MC mean", "policy_mc_mean", "{:.4f}"),
            ("exact mean", "exact_mean", "{:.4f}"),
            (f"MSE critic-MC (C∖T, {scored})", "mse_critic_vs_mc", "{:.2e}"),
            (f"MSE critic-exact (C∖T, {scored})", "mse_critic_vs_exact", "{:.2e}"),
            (f"MSE critic-MC (all {total})", "mse_critic_vs_mc_all_states", "{:.2e}"),
            (f"MSE critic-exact (all {total})", "mse_critic_vs_exact_all_states", "{:.2e}"),
            ("MSE MC-exact", "mse_policy_mc_vs_exact", "{:.2e}"),
            (f"policy {ps}", f"policy_mc_mean_{ps}", "{:.4f}"),
            (f"exact {ps}", f"exact_mean_{ps}", "{:.4f}"),
            (f"gap {ps}", f"optimality_gap_{ps}", "{:+.4f}"),
            ("over baseline", f"advantage_over_baseline_{ps}", "{:+.4f}"),
            ("gap by regret", "regret_sum", "{:+.4f}")]
    console = Console(width=width)
    head_w = max(len(head) for head, _, _ in cols)
    if head_w + 13 * (len(members) + (ens is not None)) + 4 <= console.width:
        # one row per metric, one column per member
        heads = [f"member {m['member']} (seed {m['seed']})" for m in members]

        def cells(key: str, fmt: str) -> list[str]:
            return [fmt.format(m[key]) if key in m else "—" for m in members]
    else:  # too narrow for a column per member (K = 8 at 80 columns): their summary
        table.caption = (f"median, min, max over the {len(members)} members (a column per "
                         f"member: a wider terminal, --json, or the evaluation file)")
        heads = ["median", "min", "max"]

        def cells(key: str, fmt: str) -> list[str]:
            vals = np.array([m[key] for m in members if key in m], dtype=float)
            if not len(vals):
                return ["—"] * 3
            return [fmt.format(v) for v in (np.median(vals), vals.min(), vals.max())]
    table.add_column("metric")
    for head in heads:
        table.add_column(head, justify="right")
    if ens is not None:
        table.add_column("ensemble", justify="right", style="bold")
    for head, key, fmt in cols:
        row = cells(key, fmt)
        if ens is not None:
            row.append(fmt.format(ens[key]) if key in ens else "—")
        table.add_row(head, *row)
    console.print(table)
    m0 = members[0]
    if "mse_critic_vs_mc_se" in m0:
        console.print(f"MC standard errors (member 0): MSE critic-MC +- "
                      f"{m0['mse_critic_vs_mc_se']:.1e} (noise floor {m0['mc_noise_floor']:.1e})"
                      f"; policy {ps} mean +- {m0[f'policy_mc_mean_{ps}_se']:.1e}")
    if ens is not None and "calibration" in ens:
        c = ens["calibration"]
        console.print(f"ensemble band: Psi* inside the members' \\[min, max] at "
                      f"{c['band_coverage']:.0%} of {ps} (nominal {c['band_nominal']:.0%}); "
                      f"mean +- t s/sqrt(K) at 90%: {c['coverage'][c['levels'].index(0.9)]:.0%}")
    console.print(f"exact: {result['exact']}; written: {result['evaluation_file']}")
    for f in result.get("figures", []):
        console.print(f"written: {f}")
