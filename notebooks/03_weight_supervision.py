# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     notebook_metadata_filter: -jupytext.text_representation.jupytext_version
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Weight supervision: what the strategies R1-R6 do
#
# The paper's main ablation (Table III) trains the same TriPatchRefiner with different supervision of
# its confidence weights $W$ and compares them with the coarse flow alone and with OpenCV KLT:
#
# | row | W | supervised by |
# |---|---|---|
# | R1 | I | CoarseFlowNet only (no refiner) |
# | R2 | I | offset loss only (`fixed`) |
# | R3 / R4 | $sI$ / $W(s, \alpha, \beta)$ | Gaussian NLL of the GT position, pixels (`nll_iso` / `nll_aniso`) |
# | R5 / R6 | $sI$ / $W(s, \alpha, \beta)$ | differentiable triangulation, normalised coordinates (`tri_iso` /
# `tri_aniso`, KLTNet) |
# | KLT | I | OpenCV pyramidal LK (VINS-Mono settings) |
#
# This notebook reads an **experiment run directory** written by `python -m experiments.run`
# (`experiments/README.md`): the per-row metrics in `rows/<row>.json`, the per-observation errors in
# `rows/<row>_errors.npy`, and, for the weights themselves, the trained refiners under `train/` and
# the held-out data the run evaluated on. Which run:
#
# 1. the directory named by the environment variable `KLTNET_RUN_DIR`, else
# 2. `experiments/results/smoke/` in the repository if it holds a finished run, else
# 3. the `smoke` preset run here into a temporary directory, removed at the end (2-3 minutes on 2
#    cores: it renders a tiny dataset and trains each refiner for 2 steps from a *random*
#    CoarseFlowNet -- it exercises the pipeline, its numbers mean nothing). To keep such a run, set
#    `KLTNET_RUN_DIR` to an empty or new directory: the smoke preset is then run into it.
#
# For real numbers point `KLTNET_RUN_DIR` at a `cpu` or `paper` preset run.

# %%
# %matplotlib inline
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Markdown, display
from scipy.stats import spearmanr

t_start = time.perf_counter()
# the experiments package lives in the repository (it is not installed): find the root from here
ROOT = next(p for p in [Path.cwd(), *Path.cwd().parents] if (p / "experiments" / "run.py").exists())
sys.path.insert(0, str(ROOT))

from experiments.configs import TABLES, make_experiment  # noqa: E402
from experiments.report import COLUMNS  # noqa: E402
from experiments.run import run_experiment  # noqa: E402
from kltnet_jax.viz import (  # noqa: E402
    markdown_table,
    precision_curve_figure,
    temporal_boxplot_figure,
)

COMMITTED = ROOT / "experiments" / "results" / "smoke"
if os.environ.get("KLTNET_RUN_DIR"):
    # a directory without a run in it gets the smoke preset, and keeps it
    RUN_DIR = Path(os.environ["KLTNET_RUN_DIR"]).expanduser().resolve()
    RUN_SMOKE, KEEP = not (RUN_DIR / "config.json").exists(), True
elif (COMMITTED / "config.json").exists() and (COMMITTED / "rows").is_dir():
    RUN_DIR, RUN_SMOKE, KEEP = COMMITTED, False, True
else:  # a scratch run, removed at the end of the notebook
    RUN_DIR, RUN_SMOKE, KEEP = Path(tempfile.mkdtemp(prefix="kltnet_smoke_")), True, False
print(f"run directory: {RUN_DIR}" + ("  (running the smoke preset into it)" if RUN_SMOKE else ""))

# %% [markdown]
# ## Running the smoke preset (only when no run directory was given)
#
# In two parts, each well inside a notebook cell's time limit: first data generation, the random
# CoarseFlowNet, the rows without training (R1, KLT) and R2-R3, then R4-R6. Rows already finished in
# the directory are skipped (`run_experiment` resumes), so rerunning these cells is cheap.

# %%
if RUN_SMOKE:
    SMOKE = make_experiment("smoke", RUN_DIR)
    run_experiment(SMOKE, RUN_DIR, only=("R1", "KLT", "R2", "R3"))

# %%
if RUN_SMOKE:
    run_experiment(SMOKE, RUN_DIR, only=("R4", "R5", "R6"))

# %% [markdown]
# ## The run
#
# Rows are read straight from `rows/*.json` (what `tables.md` is made from).

# %%
CONFIG = json.loads((RUN_DIR / "config.json").read_text())
results, errors = {}, {}
for path in sorted((RUN_DIR / "rows").glob("*.json")):
    r = json.loads(path.read_text())
    results[r["row"]] = r
    epath = path.with_name(f"{r['row']}_errors.npy")
    if epath.exists():
        errors[r["row"]] = np.load(epath)
ORDER = [n for n in ("R1", "R2", "R3", "R4", "R5", "R6", "KLT", "KLT-FB", "DIS") if n in results]
ORDER += [n for n in results if n not in ORDER]
failed = sorted(p.name.split(".")[0] for p in (RUN_DIR / "rows").glob("*.error.txt"))
any_row = results[ORDER[0]]
print(
    f"preset {CONFIG['preset']!r}: {len(results)} rows ({', '.join(ORDER)})" + (f"; FAILED: {failed}" if failed else "")
)
print(
    f"evaluated on {len(any_row['eval_sequences'])} held-out sequence(s) x {any_row['eval_frames']} frames, "
    f"{any_row['tracking']['n_tracks']} tracks, {any_row['tracking']['n_obs']} scored observations per row"
)


# %% [markdown]
# ## The main table
#
# Tracking: the share of scored observations within 1/2/3/5 px, TAP-Vid's average precision, the
# median error over the first (*short*) and last (*long*) fifth of the frames, and the share of
# tracks alive at the end. Best value of each column in bold.


# %%
def value(r, section, key):
    return r.get(section, {}).get(key, float("nan"))


def table(names, columns, higher_better=()):
    # one row per run row, one column per (header, section, key, format) of COLUMNS; the best value
    # of each column (the lowest, or the highest for higher_better) in bold, counts never
    counts = ("tracks", "PnP frames")
    return Markdown(
        markdown_table(
            ["row", "label", *(c[0] for c in columns)],
            [[n, results[n]["label"], *(value(results[n], s, k) for _, s, k, _ in columns)] for n in names],
            formats=[None, None, *(c[3] for c in columns)],
            best=[
                None,
                None,
                *(None if c[0] in counts else "max" if c[0] in higher_better else "min" for c in columns),
            ],
        )
    )


TRACKING = [c for c in COLUMNS if c[1] == "tracking"]
HIGHER = {"prec@1px", "prec@2px", "prec@3px", "prec@5px", "AP (TAP-Vid)", "survival"}
main_rows = [n for n in (*TABLES["main"], "KLT") if n in results]
display(table(main_rows, TRACKING, HIGHER))

# %% [markdown]
# The estimator proxy (`kltnet_jax.eval.proxy`) asks what the weights are for: each evaluated track
# is triangulated from its live observations with GT poses (median 3-D error relative to the
# point's distance), and each frame's pose is estimated by PnP from GT 3-D points (median rotation
# error, degrees), once with $W = I$, once with the tracker's $W$, and once with $W$ after rejecting
# observations whose scale is below a quarter of the sequence's median. For rows without weights
# (R1, R2, KLT) the three coincide.

# %%
PROXY = [c for c in COLUMNS if c[1] in ("triangulation", "pnp") and not c[0].startswith("PnP trans")]
display(table(main_rows, PROXY))
others = {t: [n for n in names if n in results] for t, names in TABLES.items() if t != "main"}
for t, names in others.items():
    if len(names) > 1 and any(n not in main_rows for n in names):  # tables with rows beyond the main one
        display(Markdown(f"**{t}**"))
        display(
            table(
                names,
                [
                    c
                    for c in COLUMNS
                    if c[0]
                    in (
                        "prec@1px",
                        "prec@3px",
                        "median short [px]",
                        "median long [px]",
                        "tri rel err, W",
                        "PnP rot [deg], W",
                    )
                ],
                HIGHER,
            )
        )

# %% [markdown]
# ## Precision curves and errors over time

# %%
curves = {n: results[n]["tracking"]["precision_curve"] for n in main_rows}
display(precision_curve_figure(curves, title="Tracking precision (held-out)", figsize=(6.5, 4.0)))
box_rows = [n for n in ("KLT", "R1", "R2", "R4", "R6") if n in errors]
display(
    temporal_boxplot_figure({n: errors[n] for n in box_rows}, title="Tracking error per interval", figsize=(8.0, 3.8))
)

# %% [markdown]
# ## Estimator proxy: predicted W against W = I
#
# The bars are the proxy errors of each row with $W = I$, with its predicted $W$, and with $W$ plus
# rejection; below each pair, the ratio predicted / identity (below 1: the weights help the
# estimator).

# %%
variants = [("identity", "W = I"), ("weighted", "predicted W"), ("weighted_rej", "predicted W + rejection")]
panels = [
    ("triangulation", "rel_err_median", "median relative 3-D error"),
    ("pnp", "rot_deg_median", "median PnP rotation error [deg]"),
]
fig, axes = plt.subplots(1, 2, figsize=(12, 4), layout="constrained")
x = np.arange(len(main_rows))
for ax, (section, key, ylabel) in zip(axes, panels):
    for k, (variant, label) in enumerate(variants):
        v = [value(results[n], section, f"{variant}/{key}") for n in main_rows]
        ax.bar(x + (k - 1) * 0.27, v, width=0.27, label=label, color=f"C{k}")
    ratio = [
        value(results[n], section, f"weighted/{key}") / value(results[n], section, f"identity/{key}") for n in main_rows
    ]
    ax.set_xticks(x, [f"{n}\n{r:.3f}" for n, r in zip(main_rows, ratio)])
    ax.set(ylabel=ylabel, title=f"{section} (tick: W / I ratio)")
    ax.grid(True, axis="y", alpha=0.3)
fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center", ncols=3, fontsize=8)
plt.show()

# %% [markdown]
# ## What each strategy does to the weights
#
# The row files hold metrics, not weights, so each trained refiner is run again on the run's
# held-out data (with the run's cached CoarseFlowNet flows: the same tracks the metrics were
# computed from, `experiments.evaluate.kltnet_track`). For every live observation of frames 1..:
# the normalised scale $s$ (the refiner's scale output divided by its median over that row's
# training set, so 1 is "typical": $s = \operatorname{tr} W$ for $W = s R_\alpha
# \operatorname{diag}(\beta, 1-\beta) R_\alpha^\top$, $s = \operatorname{tr} W / 2$ for $W = sI$),
# the anisotropy $\beta_{\min} = \lambda_{\min}(W) / \operatorname{tr} W \in [0, 0.5]$ (0.5: a
# circle), and Spearman's rank correlation between $s$ and the tracking error (negative:
# the scale ranks the observations as the error does). This needs `train/*/refiner.msgpack`, the
# eval data and the flow cache (or the flow weights) in the run directory; without them the
# section says what is missing.

# %%
from experiments.configs import EvalConfig  # noqa: E402
from experiments.evaluate import EvalFlows, kltnet_track, load_eval_sequences  # noqa: E402
from kltnet_jax.pretrained import FlowPredictor, load_refiner  # noqa: E402
from kltnet_jax.tracker import TrackerConfig  # noqa: E402
from kltnet_jax.train import read_params_metadata  # noqa: E402


def strip(train_cfg):
    return {k: v for k, v in train_cfg.items() if k not in ("data", "workdir")}


def refiner_dir(row):
    # the training run of a row: train/<strategy>-<hash>/ whose recorded config is the row's
    want = strip(row["row_config"]["train"])
    for cfg_path in sorted((RUN_DIR / "train").glob(f"{want['strategy']}-*/config.json")):
        if (
            strip(json.loads(cfg_path.read_text())["experiment"]) == want
            and (cfg_path.parent / "refiner.msgpack").exists()
        ):
            return cfg_path.parent
    return None


weight_rows = [n for n in main_rows if results[n]["method"] == "kltnet"]
dirs = {n: refiner_dir(results[n]) for n in weight_rows}
ev = CONFIG["eval"]
eval_root = RUN_DIR / "data" / "eval" if (RUN_DIR / "data" / "eval").is_dir() else Path(CONFIG["eval_data"])
flow_path = Path(CONFIG["flow_weights"]) if CONFIG["flow_weights"] else RUN_DIR / "flow" / "coarse_flow_random.msgpack"
cache = RUN_DIR / "cache" / "eval_flow"
cache_ids = sorted(p.name for p in cache.glob("*") if p.is_dir())
if flow_path.exists():
    flow_id = read_params_metadata(flow_path)["sha256"][:16]
else:  # the flow weights may not travel with the run directory; its flow cache names them
    flow_id = cache_ids[0] if len(cache_ids) == 1 else None
missing = [f"refiner of {n}" for n, d in dirs.items() if d is None]
missing += [str(eval_root)] if not eval_root.exists() else []
missing += [f"{flow_path} (or a single flow cache in {cache})"] if flow_id is None else []
weights = {}
if missing:
    print("weights section skipped; missing:", ", ".join(missing))
else:
    seqs = load_eval_sequences(
        eval_root, EvalConfig(sequences=ev["sequences"], frames=ev["frames"], n_intervals=ev["n_intervals"])
    )

    def flows(seq):
        # the run's cached CoarseFlowNet flows; anything missing is computed into a scratch cache,
        # never written into the run directory
        path = cache / flow_id / f"{seq.name}_{len(seq.frames)}.npy"
        if path.exists():
            return np.load(path)
        return EvalFlows(FlowPredictor.load(flow_path), flow_id, Path(tempfile.mkdtemp()))(seq)

    tracker_cfg = TrackerConfig(**ev["tracker"])
    for n in weight_rows:
        model, params, meta = load_refiner(dirs[n] / "refiner.msgpack")
        med = float(meta.get("median_scale", 1.0))
        s_all, beta_all, err_all = [], [], []
        for seq in seqs:
            res = kltnet_track(model, params, med, seq.frames, flows(seq), seq.gt[0], tracker_cfg)
            live = np.cumprod(res.valid, axis=0).astype(bool)[1:]
            W = res.weights[1:][live]
            lam = np.linalg.eigvalsh(0.5 * (W + np.swapaxes(W, -1, -2)))
            tr = np.trace(W, axis1=-2, axis2=-1)
            s = tr if model.config.weights == "anisotropic" else tr / 2  # W = s R diag(b, 1-b) R^T, or s I
            s_all.append(s), beta_all.append(lam[:, 0] / np.maximum(tr, 1e-12))
            err_all.append(np.linalg.norm(res.tracks[1:] - seq.gt[1:], axis=-1)[live])
        weights[n] = {
            "weights": model.config.weights,
            "median_scale": med,
            "s": np.concatenate(s_all),
            "beta": np.concatenate(beta_all),
            "err": np.concatenate(err_all),
        }

    def rho_text(w):
        if np.ptp(w["s"]) == 0:  # a rank correlation needs ranks: W = I (R2), or a constant scale
            return "n/a (s constant)"
        return f"{spearmanr(w['s'], w['err']).statistic:+.2f}"

    rows = []
    for n, w in weights.items():
        q = np.quantile(w["s"], [0.1, 0.5, 0.9])
        rows.append(
            [
                n,
                w["weights"],
                w["median_scale"],
                " / ".join(f"{v:.3g}" for v in q),
                np.median(w["beta"]),
                rho_text(w),
                len(w["s"]),
            ]
        )
    display(
        Markdown(
            markdown_table(
                [
                    "row",
                    "W",
                    "training median scale",
                    "s: 10% / 50% / 90%",
                    "beta_min median",
                    "Spearman(s, error)",
                    "observations",
                ],
                rows,
                formats=[None, None, "{:.3g}", None, "{:.3f}", None, None],
            )
        )
    )

# %%
if weights:
    fig, (ax0, ax1, ax2) = plt.subplots(1, 3, figsize=(14, 4), layout="constrained")
    names = list(weights)
    ax0.boxplot([np.log10(np.maximum(weights[n]["s"], 1e-6)) for n in names], showfliers=False)
    ax0.set_xticks(np.arange(1, len(names) + 1), names)
    ax0.set(ylabel="log10 normalised scale s", title="scale of W per observation")
    ax1.boxplot([weights[n]["beta"] for n in names], showfliers=False)
    ax1.set_xticks(np.arange(1, len(names) + 1), names)
    ax1.set(ylabel="beta_min = lambda_min / tr W", ylim=(-0.02, 0.52), title="anisotropy (0.5 = isotropic)")
    for k, n in enumerate(names):
        w = weights[n]
        ax2.scatter(np.maximum(w["s"], 1e-6), np.maximum(w["err"], 1e-3), s=6, alpha=0.5, color=f"C{k}", label=n)
    ax2.set(
        xscale="log",
        yscale="log",
        xlabel="normalised scale s",
        ylabel="tracking error [px]",
        title="scale against error",
    )
    ax2.legend(fontsize=8)
    for ax in (ax0, ax1, ax2):
        ax.grid(alpha=0.3)
    plt.show()

# %% [markdown]
# Reading it: R2 has no weights ($W = I$, $s = 1$, $\beta_{\min} = 0.5$); R3 and R5 predict only a
# scale; R4 and R6 also an orientation and anisotropy. What the strategies should differ in is the
# spread of $s$ and its correlation with the error (a weight that ranks observations like the error
# does is what lets the estimator discount bad ones), and, for the triangulation-supervised rows,
# whether that translates into the proxy ratios above. With the smoke preset's two training steps
# and random CoarseFlowNet, every row is still at its initialisation.

# %%
if not KEEP:
    import shutil

    shutil.rmtree(RUN_DIR, ignore_errors=True)
    print(f"removed the scratch run {RUN_DIR}")
print(f"notebook ran in {time.perf_counter() - t_start:.1f} s")
