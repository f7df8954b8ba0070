"""The paper's figures from an experiment's ``results`` dict (matplotlib, optional extra).

:func:`all_figures` writes ``fig4_flow.png`` (demonstrator flow fields),
``fig5_leverages.png`` (leverage per demonstrator, coloured by true mode),
``fig6_metrics.png`` (collision ratio and lane deviation against the number of cars) and
``fig7_trajectories.png`` (an example run of each policy on both tracks);
:func:`sweep_figures` the contamination sweeps' ``sweep_<study>.png`` and
:func:`curve_figure` the learning curve's ``curve.png``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from levjax import sim
from levjax._io import atomic_write
from levjax.experiment.names import COLOURS, LABELS, TRACKS

if TYPE_CHECKING:
    from jax.typing import ArrayLike

__all__ = [
    "MODE_COLOURS",
    "POLICY_COLOURS",
    "all_figures",
    "curve_figure",
    "flow_figure",
    "leverage_figure",
    "leverage_histogram",
    "metrics_figure",
    "sweep_figures",
    "trajectory_figure",
]

MODE_COLOURS = {"safe": "tab:blue", "inexperienced": "tab:green", "aggressive": "tab:red"}
#: pipeline policy -> its colour (a read-only view of :data:`levjax.variants.VARIANTS`)
POLICY_COLOURS = COLOURS


def _plt():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt


def _car(ax, plt, s, d):
    corner_s, corner_d, length, width = sim.car_box(s, d)
    ax.add_patch(plt.Rectangle((corner_s, corner_d), length, width, color="k", alpha=0.6))


def all_figures(results: dict, out: str | Path) -> list[str]:
    """Write every figure into ``out``; returns the file names (empty without matplotlib)."""
    plt = _plt()
    if plt is None:
        print("matplotlib is not installed (pip install 'levjax[plot]'): figures skipped")
        return []
    out = Path(out)
    names = []
    for fn in (flow_figure, leverage_figure, metrics_figure, trajectory_figure):
        fig, name = fn(results, plt)
        _save(fig, plt, out / name)
        names.append(name)
    return names


def leverage_histogram(
    leverages: ArrayLike, path: str | Path, labels: Sequence[str] | None = None
) -> Path | None:
    """A histogram of per-demonstrator leverages (``levjax leverages``) saved as PNG at
    ``path``; stacked by ``labels`` (e.g. true modes) when given. Returns the path, or
    None without matplotlib."""
    plt = _plt()
    if plt is None:
        return None
    g = np.asarray(leverages, np.float64).ravel()
    bins = np.linspace(-1.0, 1.0, 21)
    fig, ax = plt.subplots(figsize=(6, 3.4))
    if labels is None:
        ax.hist(g, bins=bins, color="tab:blue", edgecolor="k")
    else:
        lab = np.asarray(labels).ravel()
        kinds = list(dict.fromkeys(lab.tolist()))
        ax.hist([g[lab == k] for k in kinds], bins=bins, stacked=True, label=kinds, edgecolor="k")
        ax.legend(fontsize=8)
    ax.set_xlabel("leverage γ (1 = agrees with the consensus, 0 = ignored, < 0 = opposed)")
    ax.set_ylabel("demonstrators")
    ax.set_title(f"leverages of {g.size} demonstrators")
    return _save(fig, plt, Path(path))


def _save(fig, plt, path: Path) -> Path:
    """``fig`` as a PNG at ``path``, written atomically (an old figure stays whole until
    the new one is complete), then closed."""
    try:
        return atomic_write(
            path, lambda f: fig.savefig(f, format="png", dpi=110, bbox_inches="tight")
        )
    finally:
        plt.close(fig)


def flow_figure(results: dict, plt: Any) -> Any:
    flow = results["flow"]
    s, d = np.asarray(flow["s"]), np.asarray(flow["d"])
    S, D = np.meshgrid(s, d)
    fig, axes = plt.subplots(1, 3, figsize=(16, 3.8), sharey=True)
    for ax, mode in zip(axes, ("safe", "inexperienced", "aggressive"), strict=True):
        th = np.asarray(flow[mode])
        mesh = ax.pcolormesh(S, D, th, cmap="coolwarm", vmin=-0.5, vmax=0.5, shading="nearest")
        sub = (slice(None), slice(None, None, 4))
        ax.quiver(S[sub], D[sub], np.cos(th[sub]), np.sin(th[sub]), angles="xy", scale=25)
        cs, cd = flow["car"]
        _car(ax, plt, cs, cd)
        edges, dividers = sim.lane_lines()
        for y in edges:
            ax.axhline(y, color="k", lw=1.5)
        for y in dividers:
            ax.axhline(y, color="k", lw=0.8, ls="--")
        ax.set_title(f"{mode} demonstrator")
        ax.set_xlabel("s (m)")
    axes[0].set_ylabel("d (m)")
    fig.colorbar(mesh, ax=list(axes), label="desired heading (rad, + = left)", shrink=0.9)
    fig.suptitle("Fig. 4: desired heading of each demonstrator mode (a car in the centre lane)")
    return fig, "fig4_flow.png"


def leverage_figure(results: dict, plt: Any) -> Any:
    kinds = list(results["leverage"])
    fig, axes = plt.subplots(1, len(kinds), figsize=(7 * len(kinds), 3.6), squeeze=False)
    for ax, kind in zip(axes[0], kinds, strict=True):
        lev = results["leverage"][kind]
        g, m = np.asarray(lev["gamma"]), np.asarray(lev["mode"])
        idx = np.arange(g.size)
        names = lev.get("mode_names", list(MODE_COLOURS))
        for k, name in enumerate(names):
            sel = m.ravel() == k
            if sel.any():
                c = MODE_COLOURS.get(name, f"C{k + 3}")
                ax.scatter(idx[sel], g.ravel()[sel], s=14, c=c, label=name)
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_ylim(-1.05, 1.05)
        ax.set_xlabel("demonstrator (all partitions)")
        ax.set_ylabel("leverage γ")
        ax.set_title(f"{kind} features")
        ax.legend(loc="lower left", fontsize=8)
    fig.suptitle("Fig. 5: optimised leverage of every demonstrator, coloured by true mode")
    return fig, "fig5_leverages.png"


def metrics_figure(results: dict, plt: Any) -> Any:
    kinds = list(results["scores"])
    cars = results["config"]["car_counts"]
    fig, axes = plt.subplots(
        2, 2 * len(kinds), figsize=(5 * 2 * len(kinds), 7), squeeze=False, sharex=True
    )
    for j, kind in enumerate(kinds):
        for t, t_name in enumerate(TRACKS):
            col = 2 * j + t
            for name, sc in results["scores"][kind].items():
                kw = dict(color=POLICY_COLOURS.get(name), marker="o", ms=3, label=LABELS[name])
                axes[0, col].plot(cars, sc[t_name]["collision_ratio"], **kw)
                axes[1, col].plot(cars, sc[t_name]["lane_deviation"], **kw)
            axes[0, col].set_title(f"{t_name} track, {kind}")
            axes[0, col].set_ylim(-0.03, 1.03)
            axes[1, col].set_xlabel("number of cars")
    axes[0, 0].set_ylabel("collision ratio")
    axes[1, 0].set_ylabel("lane deviation (m)")
    axes[0, -1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))  # beside
    fig.suptitle("Fig. 6: collision ratio and lane deviation against the number of cars")
    return fig, "fig6_metrics.png"


def trajectory_figure(results: dict, plt: Any) -> Any:
    """Each policy's example run in track coordinates (arc length s, lateral offset d):
    the curved track's bends are taken out, so both tracks read the same way."""
    kind = list(results["scores"])[0]
    fig, axes = plt.subplots(2, 1, figsize=(14, 7), sharex=True)
    length = results["config"]["track_length"]
    for ax, t_name in zip(axes, TRACKS, strict=True):
        edges, dividers = sim.lane_lines()
        for d in edges:
            ax.axhline(d, color="k", ls="-", lw=1.2)
        for d in dividers:
            ax.axhline(d, color="k", ls="--", lw=0.7)
        first = next(iter(results["scores"][kind].values()))[t_name]["example"]
        for cs, cl in zip(first["car_s"], first["car_lane"], strict=True):
            _car(ax, plt, cs, float(sim.lane_centre(cl)))
        for name, sc in results["scores"][kind].items():
            ex = sc[t_name]["example"]
            lab = LABELS[name] + (" (collided)" if ex["collided"] else "")
            ax.plot(ex["s"], ex["d"], color=POLICY_COLOURS.get(name), lw=1.4, label=lab)
        ax.set_xlim(0, length)
        ax.set_ylim(-6, 6)
        ax.set_ylabel("d (m)")
        ax.set_title(f"{t_name} track, {kind} features ({len(first['car_s'])} cars)")
    axes[-1].set_xlabel("s (m)")
    axes[0].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.suptitle("Fig. 7: one run of every policy (same scenario), in track coordinates")
    return fig, "fig7_trajectories.png"


def sweep_figures(result: dict, out: str | Path) -> list[str]:
    """``sweep_<study>.png`` for every study of a :func:`~levjax.experiment.studies.run_sweep`
    dict: per feature set the max collision ratio, the lane deviation and the leverage AUC
    against the contaminated share, one line per learner (the seed mean), the seeds'
    range shaded. Returns the file names (empty without matplotlib)."""
    from levjax.experiment.tables import curves

    plt = _plt()
    if plt is None:
        print("matplotlib is not installed (pip install 'levjax[plot]'): figures skipped")
        return []
    names = []
    for name, st in result["studies"].items():
        feats = sorted({f for c in st["cells"] for f in c["features"]})
        fig, axes = plt.subplots(
            len(feats), 3, figsize=(15, 3.6 * len(feats)), squeeze=False, sharex=True
        )
        for i, f in enumerate(feats):
            for p in st["cells"][0]["features"][f]["scores"]:
                for ax, metric in zip(
                    axes[i, :2], ("max_collision", "lane_deviation"), strict=True
                ):
                    shares, per = curves(st, f, p, metric)
                    _band(ax, shares, per, POLICY_COLOURS.get(p), LABELS.get(p, p))
            shares, per = curves(st, f, None, "auc")
            _band(axes[i, 2], shares, per, "k", "leverage AUC")
            axes[i, 0].axhline(result["breakdown"], color="k", lw=0.6, ls=":")
            axes[i, 0].set_ylim(-0.03, 1.03)
            axes[i, 2].set_ylim(-0.03, 1.03)
            axes[i, 0].set_ylabel(f"{f}\nmax collision ratio")
            axes[i, 1].set_ylabel("lane deviation (m)")
            axes[i, 2].set_ylabel("AUC safe vs the rest")
        for ax in axes[-1]:
            ax.set_xlabel(f"{st['mode']} share of {st['total']} demonstrators")
        axes[0, 0].legend(fontsize=7, loc="upper left")
        fixed = ", ".join(f"{k} {v}" for k, v in st["fixed"].items())
        fig.suptitle(
            f"Contamination sweep `{name}` ({fixed} fixed): mean of seeds "
            f"{result['seeds']}, their range shaded"
        )
        fname = f"sweep_{name}.png"
        _save(fig, plt, Path(out) / fname)
        names.append(fname)
    return names


def _band(ax, shares, per, colour, label):
    """The seed mean of ``per`` (one list of seeds' values per share) with its range."""
    ok = [i for i, v in enumerate(per) if np.isfinite(v).any()]
    x = np.asarray(shares)[ok]
    vals = [np.asarray(per[i], float) for i in ok]
    ax.plot(x, [np.nanmean(v) for v in vals], color=colour, marker="o", ms=3, label=label)
    lo, hi = [np.nanmin(v) for v in vals], [np.nanmax(v) for v in vals]
    ax.fill_between(x, lo, hi, color=colour, alpha=0.15, lw=0)


def curve_figure(result: dict, out: str | Path) -> list[str]:
    """``curve.png`` of a :func:`~levjax.experiment.curves.run_curve` dict: per feature
    set the max collision ratio and the lane deviation against the training-set size (log
    axis), one line per learner (the seed mean), the seeds' range shaded. Returns the
    file names (empty without matplotlib)."""
    from levjax.experiment.tables import curve_values

    plt = _plt()
    if plt is None:
        print("matplotlib is not installed (pip install 'levjax[plot]'): figures skipped")
        return []
    feats = list(dict.fromkeys(r["features"] for r in result["runs"]))
    fig, axes = plt.subplots(
        len(feats), 2, figsize=(11, 3.6 * len(feats)), squeeze=False, sharex=True
    )
    for i, f in enumerate(feats):
        for p in result["config"]["policies"]:
            for ax, metric in zip(axes[i], ("max_collision", "lane_deviation"), strict=True):
                sizes, per = curve_values(result, f, p, metric)
                _band(ax, sizes, per, POLICY_COLOURS.get(p), LABELS[p])
        axes[i, 0].set_ylim(-0.03, 1.03)
        axes[i, 0].set_ylabel(f"{f}\nmax collision ratio")
        axes[i, 1].set_ylabel("lane deviation (m)")
    for ax in axes[-1]:
        ax.set_xscale("log")
        ax.set_xlabel("training demonstrations")
    axes[0, 0].legend(fontsize=7, loc="upper right")
    fig.suptitle(f"Learning curve: mean of seeds {result['seeds']}, their range shaded")
    _save(fig, plt, Path(out) / "curve.png")
    return ["curve.png"]
