"""``symnet demo``: the whole pipeline on the built-in procedural objects, offline, in one command.

Stages (each a library call a user can make too), all under ``OUT_DIR``:

1. ``dataset/``: a synthetic BOP dataset (:func:`symnet.synth.make_dataset`, built-in objects).
2. ``dataset/symcode/``: SymCode tables (:func:`symnet.encoding.encode_dataset`).
3. ``run/``: ``cpu_small`` training (:func:`symnet.data.build_train_data` then
   :func:`symnet.train.fit`, i.e. :func:`symnet.train.train` in two steps) for the time budget
   (``train.max_minutes``).
4. ``results_cpr.csv``, ``results_epnp.csv``: :func:`symnet.infer.predict` with GT boxes on the
   test split, with the CPR head and with EPnP-RANSAC on the predicted code maps.
5. ``results_baseline.csv``: a trivial baseline — every object at the chordal mean of its
   training rotations, on the ray through the GT box centre at its mean training depth — so the
   trained scores have something to be compared with.
6. ``scores_*.json``: :func:`symnet.eval.evaluate` of each.
7. ``figures/``: loss curves, code pictures (:func:`symnet.viz.viz_code`), overlays of the
   estimated poses (:func:`symnet.viz.viz_overlay`); ``report.html`` and ``report.md``.

The default budget makes the whole demo end within :data:`DEMO_TOTAL_MINUTES` on a 2-core CPU:
the training gets what the other stages leave (their cost after training is estimated up front
as :data:`POST_TRAIN_RESERVE_MIN`).
"""

from __future__ import annotations

import csv
import html
import json
import os
import time
from pathlib import Path

import numpy as np

from symnet import bop

DEMO_TOTAL_MINUTES = 15.0
POST_TRAIN_RESERVE_MIN = 1.5  # predict x2 + eval x3 + pictures + report: 1.0 min measured on 2 loaded cores
MIN_TRAIN_MINUTES = 0.5


def _log(msg: str, t0: float) -> None:
    print(f"[demo {time.perf_counter() - t0:6.1f} s] {msg}", flush=True)


# --------------------------------------------------------------------------------------
# Trivial baseline


def chordal_mean_rotation(Rs: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations -> (3, 3) the rotation closest (Frobenius) to their arithmetic mean."""
    U, _, Vt = np.linalg.svd(np.asarray(Rs, dtype=np.float64).mean(axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def trivial_baseline(dataset_dir: str | Path, out: str | Path, train_split: str | None = None,
                     test_split: str | None = None) -> Path:
    """Write the trivial baseline's results CSV for the GT boxes of the test split.

    Per object: R = chordal mean of its training rotations, depth z = mean training t_z (mm);
    each test GT box (``infer.gt_box_detections``) gives t = z * K^-1 [u, v, 1] / 1 at the box
    centre (u, v). Score 1, time 0.
    """
    from symnet.infer import gt_box_detections

    ds = bop.BopDataset(dataset_dir)
    train_split = train_split or ds.find_split("train")
    test_split = test_split or ds.find_split("test")
    Rs: dict[int, list[np.ndarray]] = {}
    tz: dict[int, list[float]] = {}
    for g in bop.iter_gt_instances(ds, train_split, require_info=False):
        Rs.setdefault(g.obj_id, []).append(g.R)
        tz.setdefault(g.obj_id, []).append(float(g.t_mm[2]))
    mean_R = {o: chordal_mean_rotation(np.stack(v)) for o, v in Rs.items()}
    mean_z = {o: float(np.mean(v)) for o, v in tz.items()}
    dets = gt_box_detections(dataset_dir, test_split)
    cams: dict[int, dict] = {}
    ests = []
    for d in dets:
        if d.obj_id not in mean_R:
            continue
        if d.scene_id not in cams:
            cams[d.scene_id] = ds.scene_camera(test_split, d.scene_id)
        K = cams[d.scene_id][d.im_id]["cam_K"]
        x, y, w, h = d.bbox_xywh
        ray = np.linalg.solve(K, np.array([x + 0.5 * w, y + 0.5 * h, 1.0]))
        t = ray / ray[2] * mean_z[d.obj_id]
        ests.append(bop.PoseEstimate(d.scene_id, d.im_id, d.obj_id, 1.0, mean_R[d.obj_id], t, 0.0))
    bop.save_results_csv(out, ests)
    return Path(out)


# --------------------------------------------------------------------------------------
# Loss curves


def read_metrics(path: str | Path) -> dict[str, np.ndarray]:
    """A metrics CSV (header row, one row per log step) -> {column: float array}; non-numeric
    cells become NaN."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    cols: dict[str, np.ndarray] = {}
    for k in rows[0]:
        vals = []
        for r in rows:
            try:
                vals.append(float(r.get(k, "")))
            except (TypeError, ValueError):
                vals.append(np.nan)
        cols[k] = np.array(vals)
    return cols


def plot_loss_curves(metrics_csv: str | Path, out_png: str | Path) -> Path | None:
    """Plot the loss columns of a metrics CSV (``symnet.train.METRIC_KEYS``) against ``step``
    (log y); None if there is none."""
    from symnet.train import METRIC_KEYS
    from symnet.viz import _plt, _save_fig

    m = read_metrics(metrics_csv)
    step = m.get("step")
    losses = [k for k in METRIC_KEYS if k in m and np.isfinite(m[k]).any() and (m[k] > 0).any()]
    if step is None or not losses:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    for k in losses:
        ok = np.isfinite(m[k]) & np.isfinite(step) & (m[k] > 0)
        ax.plot(step[ok], m[k][ok], label=k, lw=1.5 if k.lower() in ("loss", "loss_total", "total_loss") else 1.0)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    return _save_fig(fig, Path(out_png))


def plot_bit_curves(metrics_csv: str | Path, out_png: str | Path) -> Path | None:
    """Per-bit code error vs step, one line per bit: validation (``val_bit_err_i``, solid, with
    markers) and training batches (``train_bit_err_i``, faint), chance (0.5) dashed; and the
    validation amodal IoU. None when the CSV has no bit columns."""
    from symnet.viz import _plt, _save_fig

    m = read_metrics(metrics_csv)
    step = m.get("step")
    bits = sorted(int(k.rsplit("_", 1)[1]) for k in m if k.startswith("train_bit_err_") and k[14:].isdigit())
    if step is None or not bits:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    colours = plt.get_cmap("viridis")(np.linspace(0, 0.9, len(bits)))
    for b, c in zip(bits, colours):
        tr = m[f"train_bit_err_{b}"]
        ok = np.isfinite(tr)
        ax.plot(step[ok], tr[ok], color=c, lw=0.8, alpha=0.35)
        v = m.get(f"val_bit_err_{b}")
        if v is not None and np.isfinite(v).any():
            ok = np.isfinite(v)
            ax.plot(step[ok], v[ok], color=c, lw=1.6, marker="o", ms=3, label=f"bit {b}")
    iou = m.get("val_amodal_iou")
    if iou is not None and np.isfinite(iou).any():
        ok = np.isfinite(iou)
        ax.plot(step[ok], 1.0 - iou[ok], color="red", lw=1.2, ls=":", label="1 - amodal IoU (val)")
    ax.axhline(0.5, color="grey", ls="--", lw=0.8)
    ax.set_ylim(0.0, 0.6)
    ax.set_xlabel("step")
    ax.set_ylabel("bit error in the GT amodal mask")
    ax.set_title("code bits: validation (solid) and training batches (faint)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=3)
    return _save_fig(fig, Path(out_png))


# --------------------------------------------------------------------------------------
# Report


SYM_ORDER = ("none", "continuous", "discrete")


def _f(x) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def score_rows(named_scores: list[tuple[str, dict]]) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the scores table: AR's, then ADD(-S) and e_VSD < 0.3 recall by
    symmetry type."""
    header = ["method", "AR", "AR_VSD", "AR_MSSD", "AR_MSPD"]
    header += [f"ADD(-S) {s}" for s in SYM_ORDER] + ["ADD(-S) all"]
    header += [f"VSD<0.3 {s}" for s in SYM_ORDER] + ["time/img [s]"]
    rows = []
    for name, s in named_scores:
        adds = s.get("adds_recall_0.1d") or {}
        vsd = s.get("paper_vsd_tau20mm_recall_0.3") or {}
        row = [name] + [_f(s.get(k)) for k in ("bop19_average_recall", "bop19_average_recall_vsd",
                                              "bop19_average_recall_mssd", "bop19_average_recall_mspd")]
        row += [_f((adds.get("by_symmetry") or {}).get(t)) for t in SYM_ORDER] + [_f(adds.get("recall"))]
        row += [_f((vsd.get("by_symmetry") or {}).get(t)) for t in SYM_ORDER]
        row.append(_f(s.get("bop19_average_time_per_image")))
        rows.append(row)
    return header, rows


def object_rows(named_scores: list[tuple[str, dict]]) -> tuple[list[str], list[list[str]]]:
    """Per-object ADD(-S) < 0.1 d recall of each method."""
    sym = named_scores[0][1].get("symmetry_types", {})
    header = ["object", "symmetry"] + [f"ADD(-S) {n}" for n, _ in named_scores]
    rows = []
    for o in sorted(sym, key=int):
        row = [o, sym[o]]
        for _, s in named_scores:
            row.append(_f(((s.get("adds_recall_0.1d") or {}).get("obj_recalls") or {}).get(o)))
        rows.append(row)
    return header, rows


def _md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _html_table(header: list[str], rows: list[list[str]]) -> str:
    h = "".join(f"<th>{html.escape(c)}</th>" for c in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>"


def write_report(out_dir: Path, facts: dict, named_scores: list[tuple[str, dict]],
                 figures: dict[str, list[Path]]) -> Path:
    """Write ``report.html`` and ``report.md`` (images linked relative to ``out_dir``)."""
    sh, sr = score_rows(named_scores)
    oh, orows = object_rows(named_scores)
    rel = {k: [p.relative_to(out_dir).as_posix() for p in v] for k, v in figures.items()}
    fact_rows = [[k, str(v)] for k, v in facts.items()]
    sections = [
        ("Scores (BOP 2019 protocol, GT boxes; recall by symmetry type)",
         "ADD(-S): recall of ADD (no symmetry) or ADD-S (symmetric) < 0.1 d. VSD<0.3: the paper's "
         "Table I figure (recall of e_VSD < 0.3, tau 20 mm). The trivial baseline puts every object "
         "at its mean training rotation on the GT box-centre ray at its mean training depth.",
         (sh, sr)),
        ("Per object", "", (oh, orows)),
    ]
    fig_sections = [("Training curves (losses; per-bit code errors and IoU on validation crops of the test "
                     "split)", "loss"), ("Code maps (models coloured by code and symmetry class; "
                     "per-bit code maps of training crops)", "code"),
                    ("Estimated poses over test images (left) and GT (right)", "overlay")]
    md = ["# symnet demo report", "", _md_table(["", ""], fact_rows), ""]
    hb = ["<!DOCTYPE html><html><head><meta charset='utf-8'><title>symnet demo report</title>",
          "<style>body{font-family:sans-serif;max-width:1200px;margin:auto}table{border-collapse:collapse;"
          "margin:8px 0}td,th{border:1px solid #bbb;padding:3px 7px;font-size:13px}img{max-width:100%;"
          "margin:4px 0}</style></head><body>", "<h1>symnet demo report</h1>", _html_table(["", ""], fact_rows)]
    for title, note, (h, r) in sections:
        md += [f"## {title}", "", note, "", _md_table(h, r), ""]
        hb += [f"<h2>{html.escape(title)}</h2>", f"<p>{html.escape(note)}</p>", _html_table(h, r)]
    for title, key in fig_sections:
        md += [f"## {title}", ""]
        hb.append(f"<h2>{html.escape(title)}</h2>")
        if not rel.get(key):
            md += ["(none)", ""]
            hb.append("<p>(none)</p>")
        for p in rel.get(key, []):
            md += [f"![{p}]({p})", ""]
            hb.append(f"<div><img src='{html.escape(p)}' alt='{html.escape(p)}'></div>")
    hb.append("</body></html>")
    with bop.atomic_write(out_dir / "report.md") as f:
        f.write("\n".join(md) + "\n")
    with bop.atomic_write(out_dir / "report.html") as f:
        f.write("\n".join(hb) + "\n")
    return out_dir / "report.html"


# --------------------------------------------------------------------------------------
# The demo

DEMO_MARKER = ".symnet_demo"


def _prepare_out_dir(out_dir: Path) -> None:
    """Create ``out_dir``, or clear a previous demo's outputs in it (recognised by its marker
    file); a non-empty folder that is not a demo folder is refused rather than overwritten."""
    import shutil

    if out_dir.exists() and any(out_dir.iterdir()):
        if not (out_dir / DEMO_MARKER).is_file():
            raise ValueError(f"{out_dir}: folder exists, is not empty and is not a symnet demo folder; "
                             f"choose another --out")
        for sub in ("dataset", "run", "figures"):
            if (out_dir / sub).is_dir():
                shutil.rmtree(out_dir / sub)
    out_dir.mkdir(parents=True, exist_ok=True)
    with bop.atomic_write(out_dir / DEMO_MARKER) as f:
        f.write("written by `symnet demo`; its outputs here are replaced on the next run\n")



def run_demo(out_dir: str | Path = "demo_out", minutes: float | None = None, seed: int = 0, *,
             n_train: int = 500, n_test: int = 12, width: int = 640, height: int = 480,
             config: str = "cpu_small", overrides: list[str] | None = None,
             total_minutes: float = DEMO_TOTAL_MINUTES, epnp: bool = True,
             max_overlays: int = 6, encode_min_vertices: int | None = None) -> Path:
    """Run the demo into ``out_dir``; returns the path of ``report.html``. (Long on purpose: it is
    the demo's script, the stages in order, each a call into the module a user would call.)

    ``minutes``: training budget (default: whatever keeps the whole demo within
    ``total_minutes``). ``n_train``/``n_test`` images and ``width``x``height`` size the synthetic
    dataset; ``config``/``overrides`` the training (``section.key=value``);
    ``encode_min_vertices`` the mesh densification of ``symnet encode`` (default: its own).
    """
    from symnet.config import check_non_negative, check_positive, load_config
    from symnet.data import build_train_data, build_val_crops
    from symnet.encoding import dataset_parts_path, encode_dataset
    from symnet.eval import evaluate
    from symnet.infer import predict
    from symnet.synth import make_dataset
    from symnet.train import fit
    from symnet.viz import viz_code, viz_overlay

    # bad options fail here, not after minutes of synthesis
    check_positive("minutes", minutes, allow_none=True)
    check_positive("total_minutes", total_minutes)
    check_non_negative("seed", seed)
    load_config(config, overrides or [])
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    _prepare_out_dir(out_dir)
    fig_dir = out_dir / "figures"
    fig_dir.mkdir(exist_ok=True)
    data_dir = out_dir / "dataset"

    _log(f"synthetic dataset: {n_train} train + {n_test} test images, {width}x{height}", t0)
    # scenes written in two processes where there are two cores: the same bytes, sooner
    make_dataset(data_dir, models_dir=None, obj_ids=None, n_train=n_train, n_test=n_test, seed=seed,
                 width=width, height=height, workers=min(2, os.cpu_count() or 1))
    from symnet.config import load_config

    cfg = load_config(config, overrides)
    _log(f"SymCode tables ({cfg.model.bits} bits)", t0)
    # the built-in mixture object's annotation (synth writes it)
    encode_dataset(data_dir, bits=cfg.model.bits, scheme="symcode", seed=seed,
                   parts_path=dataset_parts_path(data_dir), verbose=False,
                   **({} if encode_min_vertices is None else {"min_vertices": int(encode_min_vertices)}))

    # train() = build_train_data (pre-renders crops) + fit; called in two steps here so that the
    # budget given to fit's train.max_minutes accounts for the pre-rendering actually measured
    _log("training crops", t0)
    cfg.train.seed = int(seed)
    data = build_train_data(data_dir, cfg, progress=False)
    # validation crops: the test split's GT boxes (what the report's bit-error curves show)
    val = build_val_crops(data_dir, cfg, progress=False) if cfg.train.val_every > 0 else None
    if minutes is None:
        elapsed_min = (time.perf_counter() - t0) / 60.0
        minutes = max(MIN_TRAIN_MINUTES, total_minutes - elapsed_min - POST_TRAIN_RESERVE_MIN)
    cfg.train.max_minutes = float(minutes)
    _log(f"training {config} for {minutes:.2f} min", t0)
    t_train = time.perf_counter()
    run_dir = out_dir / "run"
    fit_result = fit(data, cfg, run_dir, val_crops=val)
    del data
    train_s = time.perf_counter() - t_train
    ckpt = run_dir / "checkpoints" / "last.pt"

    named_scores: list[tuple[str, dict]] = []
    solvers = [("SymNet (CPR)", "cpr", "results_cpr.csv")]
    if epnp:
        solvers.append(("SymNet codes + EPnP-RANSAC", "epnp-ransac", "results_epnp.csv"))
    pred_stats: dict[str, dict] = {}
    for name, solver, fname in solvers:
        _log(f"predict with GT boxes ({solver})", t0)
        pred_stats[solver] = {}
        predict(ckpt, data_dir, gt_boxes=True, out=out_dir / fname, solver=solver, progress=False,
                stats=pred_stats[solver])
        _log(f"evaluate {fname}", t0)
        named_scores.append((name, evaluate(out_dir / fname, data_dir, out=out_dir / fname.replace(
            "results", "scores").replace(".csv", ".json"), progress=False)))
    _log("trivial baseline", t0)
    trivial_baseline(data_dir, out_dir / "results_baseline.csv")
    named_scores.append(("trivial baseline", evaluate(out_dir / "results_baseline.csv", data_dir,
                                                      out=out_dir / "scores_baseline.json", progress=False)))

    _log("pictures", t0)
    figures: dict[str, list[Path]] = {"loss": [], "code": [], "overlay": []}
    metrics = run_dir / "metrics.csv"
    if metrics.is_file():
        for plot, name in ((plot_loss_curves, "loss_curves.png"), (plot_bit_curves, "bit_errors.png")):
            p = plot(metrics, fig_dir / name)
            if p is not None:
                figures["loss"].append(p)
    code_fig = viz_code(data_dir, fig_dir / "code", n_crops=1)
    figures["code"] = sorted(code_fig.glob("models_*.png")) + sorted(code_fig.glob("crops_*.png"))
    ov = viz_overlay(out_dir / "results_cpr.csv", data_dir, out_dir=fig_dir / "overlay", max_images=max_overlays)
    figures["overlay"] = sorted(ov.glob("overlay_*.png"))

    ds = bop.BopDataset(data_dir)
    info = bop.load_models_info(ds.models_dir() / "models_info.json")
    step = fit_result.step
    facts = {
        "objects": ", ".join(f"{o} ({bop.symmetry_type(i)})" for o, i in sorted(info.items())),
        "dataset": f"{data_dir} ({n_train} train, {n_test} test images, {width}x{height})",
        "training": f"{config}, {step} steps in {train_s / 60:.1f} min (budget {minutes:.2f} min)",
        "checkpoint": str(ckpt),
        "AR (CPR) vs trivial baseline": f"{_f(named_scores[0][1]['bop19_average_recall'])} vs "
                                        f"{_f(named_scores[-1][1]['bop19_average_recall'])}",
        "pose time per image (CPR)": f"{pred_stats['cpr']['pose_s'] / max(pred_stats['cpr']['images'], 1):.3f} s "
                                     f"({pred_stats['cpr']['crops']} crops in {pred_stats['cpr']['images']} images)",
        **({"EPnP-RANSAC failures (no pose, scored as misses)":
            f"{pred_stats['epnp-ransac']['epnp_failures']} of {pred_stats['epnp-ransac']['crops']} crops"}
           if "epnp-ransac" in pred_stats else {}),
        "total time": f"{(time.perf_counter() - t0) / 60:.1f} min",
    }
    with bop.atomic_write(out_dir / "summary.json") as f:
        json.dump({"facts": facts, "scores": {n: {k: s[k] for k in s if k.startswith("bop19")}
                                              for n, s in named_scores}}, f, indent=2)
    report = write_report(out_dir, facts, named_scores, figures)
    _log(f"report: {report}", t0)
    return report


__all__ = ["run_demo", "trivial_baseline", "chordal_mean_rotation", "plot_loss_curves", "plot_bit_curves",
           "read_metrics",
           "write_report", "score_rows", "DEMO_TOTAL_MINUTES"]
