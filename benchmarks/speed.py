"""Inference speed: per image and per RoI, CPR vs EPnP-RANSAC on the same maps, batch 1 vs batched.

    python benchmarks/speed.py                 # paper configuration (ResNet-34, 256 -> 128, d = 16)
    python benchmarks/speed.py --config cpu_small
    python benchmarks/speed.py --smoke         # a few images, seconds (CI)

What is timed (median over ``--images`` T-LESS-like 720x540 images with 8 detections each,
after ``--warmup`` images; ``torch.cuda.synchronize()`` around every timed block on CUDA):

- **per image, batched**: crop the 8 RoIs (DZI box, bilinear resampling), one forward pass of
  SymNet on the batch of 8 (masks, codes, CPR pose), poses to numpy: what ``symnet predict``
  does per image;
- **per image, batch 1**: the same with one RoI per forward pass;
- **pose step per RoI, on the same maps**: the CPR head (``SymNet.pose_from_maps`` on the
  sigmoid of the maps: CPR + SITE decode + allocentric to egocentric) against ``correspondences_from_maps`` + OpenCV
  ``solvePnPRansac`` (EPnP, 150 iterations, 3 px) + LM refinement — both on the SymCode maps
  (visible mask and code bits) rendered at the true pose of a real T-LESS object, so that
  RANSAC sees realistic correspondences (a randomly initialised network's maps would be noise).
- on CUDA also with bf16 autocast and with ``torch.compile``.

With ``--bit-errors e1,e2,...`` every code bit k of the rendered maps is flipped independently
with probability e_k (the last rate repeats for the finer bits): maps with the per-bit error
rates a trained network reaches in validation (``val_bit_err_i`` of its ``metrics.csv``), on
which RANSAC does its real work instead of stopping after a few iterations on perfect maps.
The RANSAC line reports the inlier ratio and the iteration count OpenCV's adaptive rule gives
for it (``log(1 - 0.99) / log(1 - w^5)``, capped at 150).

The last line is ``CPR vs EPnP-RANSAC: N.Nx`` (pose step per RoI, same maps).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
TLESS = ROOT.parent / "shared" / "data" / "tless" / "models"
K_TLESS = np.array([[1075.65, 0.0, 367.07], [0.0, 1073.90, 247.72], [0.0, 0.0, 1.0]])


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _median_ms(fn, n: int, warmup: int, device: torch.device) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(n):
        _sync(device)
        t = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times)


def _object(obj_id: int, bits: int, smoke: bool):
    """A real T-LESS object (or a built-in one without the shared data) and its SymCode table."""
    from symnet import bop
    from symnet.encoding import encode_object

    if (TLESS / "models_info.json").is_file():
        model = bop.load_object_models(TLESS, [obj_id])[obj_id]
    else:
        import tempfile

        from symnet.synth import make_dataset
        tmp = Path(tempfile.mkdtemp(prefix="symnet_speed_"))
        make_dataset(tmp / "ds", n_train=0, n_test=1, width=160, height=120)
        models = bop.load_object_models(tmp / "ds" / "models")
        model = models[sorted(models)[0]]
        print(f"note: {TLESS} absent; using built-in object {model.obj_id}")
    table = encode_object(model, bits=bits, min_vertices=8000 if smoke else None)
    return model, table


def _gt_maps(model, table, n_rois: int, out_size: int, rng: np.random.Generator):
    """Rendered SymCode maps of ``n_rois`` random poses: (mask (n,S,S) bool, codes (n,S,S)
    int64, boxes (centre (n,2), side (n,)), K)."""
    from symnet import geometry
    from symnet.labels import render_labels
    from symnet.render import Renderer

    renderer = Renderer(out_size, out_size)
    tables = {model.obj_id: table}
    masks, codes, centres, sides = [], [], [], []
    for _ in range(n_rois):
        R = geometry.random_rotation(rng)
        t = np.array([rng.uniform(-150, 150), rng.uniform(-100, 100), rng.uniform(550, 850)])
        uv = geometry.project_points(np.zeros((1, 3)), K_TLESS, R, t)[0]
        side = 1.5 * K_TLESS[0, 0] * model.diameter / t[2]
        Kc = geometry.crop_camera(K_TLESS, uv, side, out_size)
        lab = render_labels(renderer, tables, [(model.obj_id, R, t)], Kc, out_size, out_size)[0]
        masks.append(lab.visib_mask)
        codes.append(lab.code_map)
        centres.append(uv)
        sides.append(side)
    return np.stack(masks), np.stack(codes), np.stack(centres), np.array(sides)


def corrupt_bits(bits: np.ndarray, rates: list[float], rng: np.random.Generator) -> np.ndarray:
    """Flip bit k of every pixel with probability ``rates[k]`` (the last rate for k beyond the
    list); bits (n, d, S, S) {0, 1} -> same shape and dtype."""
    d = bits.shape[1]
    r = np.array([rates[min(k, len(rates) - 1)] for k in range(d)], dtype=np.float64)
    flip = rng.random(bits.shape) < r[None, :, None, None]
    return np.where(flip, 1 - bits, bits).astype(bits.dtype)


def ransac_iterations(inliers: int, n: int, max_iters: int = 150, sample: int = 5,
                      confidence: float = 0.99) -> int:
    """OpenCV's adaptive RANSAC count for inlier ratio ``inliers / n`` and ``sample`` points."""
    w = inliers / max(n, 1)
    if w >= 1.0:
        return 1
    denom = np.log(max(1e-300, 1.0 - w ** sample))
    return int(max_iters if denom >= 0 else min(max_iters, np.ceil(np.log(1.0 - confidence) / denom)))


def main(argv: list[str] | None = None) -> int:
    from symnet import geometry
    from symnet.config import load_config
    from symnet.infer import (
        code_lookup,
        correspondences_from_maps,
        decode_code_bits,
        solve_epnp_ransac,
    )
    from symnet.model import build_model

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="tless_pbr")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--images", type=int, default=100)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--rois", type=int, default=8)
    p.add_argument("--obj", type=int, default=5, help="T-LESS object for the pose-step maps")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    p.add_argument("--smoke", action="store_true")
    p.add_argument("--bit-errors", default=None,
                   help="per-bit error rates e1,e2,... to corrupt the maps with (module doc)")
    a = p.parse_args(argv)
    rates = [float(x) for x in a.bit_errors.split(",")] if a.bit_errors else None
    if rates is not None and not all(0.0 <= r <= 1.0 for r in rates):
        p.error(f"--bit-errors: rates must be in [0, 1], got {a.bit_errors}")
    if a.smoke:
        a.images, a.warmup = 3, 1
        if a.config == "tless_pbr":
            a.config = "cpu_small"
    if a.threads:
        torch.set_num_threads(a.threads)
    dev = torch.device(a.device)
    cfg = load_config(a.config)
    m = cfg.model
    rng = np.random.default_rng(0)

    model, table = _object(a.obj, m.bits, a.smoke)
    net = build_model(m, [model.obj_id]).to(dev).eval()
    S_in, S_out = m.input_size, m.output_size
    print(f"device {dev} ({torch.cuda.get_device_name(dev) if dev.type == 'cuda' else 'CPU'}), "
          f"torch threads {torch.get_num_threads()}, config {a.config}: {m.backbone} "
          f"(layers {m.backbone_layers}), {S_in} -> {S_out}, d = {m.bits}, {a.rois} RoIs per image")

    # -- per image: crop + network + poses ------------------------------------------------
    images = rng.integers(0, 255, (4, 540, 720, 3), dtype=np.uint8)  # content does not change the cost
    boxes = [(np.array([rng.uniform(100, 620), rng.uniform(100, 440)]), rng.uniform(60, 220))
             for _ in range(a.rois)]
    K_t = torch.as_tensor(K_TLESS, dtype=torch.float32, device=dev).expand(a.rois, 3, 3)
    centres = torch.as_tensor(np.stack([b[0] for b in boxes]), dtype=torch.float32, device=dev)
    sides = torch.as_tensor([b[1] for b in boxes], dtype=torch.float32, device=dev)
    obj_index = torch.zeros(a.rois, dtype=torch.long, device=dev)
    counter = [0]

    def crops() -> torch.Tensor:
        img = images[counter[0] % len(images)]
        counter[0] += 1
        c = np.stack([geometry.crop_image(img, b[0], b[1], S_in) for b in boxes])
        return torch.from_numpy(c).to(dev).permute(0, 3, 1, 2).float().div_(255.0)

    def run(net_fn, batch: int, autocast: bool = False):
        def f():
            x = crops()
            with torch.inference_mode(), torch.autocast(dev.type, dtype=torch.bfloat16, enabled=autocast):
                for i in range(0, a.rois, batch):
                    sl = slice(i, i + batch)
                    out = net_fn(x[sl], obj_index[sl], centres[sl], sides[sl], K_t[sl])
                    out["R"].float().cpu().numpy(), out["t_mm"].float().cpu().numpy()
        return f

    rows = []
    t_img = _median_ms(run(net, a.rois), a.images, a.warmup, dev)
    rows.append(("per image, batched RoIs (fp32)", t_img, t_img / a.rois))
    n_b1 = max(3, a.images // 4) if dev.type == "cpu" else a.images
    t_b1 = _median_ms(run(net, 1), n_b1, a.warmup, dev)
    rows.append(("per image, batch 1 (fp32)", t_b1, t_b1 / a.rois))
    if dev.type == "cuda":
        t_bf = _median_ms(run(net, a.rois, autocast=True), a.images, a.warmup, dev)
        rows.append(("per image, batched RoIs (bf16)", t_bf, t_bf / a.rois))
        try:
            compiled = torch.compile(net)
            t_c = _median_ms(run(compiled, a.rois, autocast=True), a.images, max(a.warmup, 3), dev)
            rows.append(("per image, batched RoIs (bf16 + torch.compile)", t_c, t_c / a.rois))
        except Exception as e:  # compile needs a working triton toolchain
            print(f"torch.compile unavailable: {e}")

    # -- pose step on the same maps ----------------------------------------------------------
    masks, codes, mc, ms = _gt_maps(model, table, a.rois, S_out, rng)
    bits = np.stack([(codes >> (m.bits - 1 - k)) & 1 for k in range(m.bits)], axis=1)
    bits = np.where(codes[:, None] >= 0, bits, 0)
    if rates is not None:
        bits = np.where(codes[:, None] >= 0, corrupt_bits(bits, rates, rng), 0)
        codes = np.where(codes >= 0, decode_code_bits(bits), -1)
    logit = lambda x: (x.astype(np.float32) * 2.0 - 1.0) * 8.0  # noqa: E731  confident maps
    dense = np.concatenate([logit(masks[:, None]), logit(codes[:, None] >= 0), logit(bits)], axis=1)
    dense_t = torch.as_tensor(dense, device=dev)
    mc_t = torch.as_tensor(mc, dtype=torch.float32, device=dev)
    ms_t = torch.as_tensor(ms, dtype=torch.float32, device=dev)
    lookup = code_lookup(table, m.bits)
    roi = [0]

    def cpr_step():
        i = roi[0] % a.rois
        roi[0] += 1
        with torch.inference_mode():
            pose = net.pose_from_maps(torch.sigmoid(dense_t[i:i + 1]), obj_index[:1], mc_t[i:i + 1],
                                      ms_t[i:i + 1], K_t[:1])
            pose["R"].cpu().numpy(), pose["t_mm"].cpu().numpy()

    n_corr, n_iter, ratio = [], [], []

    def epnp_step():
        i = roi[0] % a.rois
        roi[0] += 1
        p2, p3 = correspondences_from_maps(masks[i], codes[i], lookup, mc[i], ms[i])
        n_corr.append(len(p2))
        _, _, _, n_in = solve_epnp_ransac(p2, p3, K_TLESS)
        ratio.append(n_in / max(len(p2), 1))
        n_iter.append(ransac_iterations(n_in, len(p2)))

    n_pose = max(a.images, 20)
    t_cpr = _median_ms(cpr_step, n_pose, a.warmup, dev)
    t_pnp = _median_ms(epnp_step, n_pose, a.warmup, torch.device("cpu"))
    rows.append(("pose step per RoI: CPR head", t_cpr, t_cpr))
    rows.append((f"pose step per RoI: EPnP-RANSAC ({int(np.median(n_corr))} corr.)", t_pnp, t_pnp))
    maps = "true maps" if rates is None else f"maps with bit errors {a.bit_errors}"
    print(f"RANSAC on {maps}: inlier ratio median {np.median(ratio):.3f}, adaptive iterations median "
          f"{int(np.median(n_iter))} (of 150)")

    print(f"\nmedian over {a.images} images after {a.warmup} warm-up (batch 1: {n_b1} images)")
    print(f"| {'what':55s} | per image [ms] | per RoI [ms] |")
    print(f"|{'-' * 57}|----------------|--------------|")
    for name, per_img, per_roi in rows:
        img_col = f"{per_img:14.2f}" if not name.startswith("pose") else f"{'':14s}"
        print(f"| {name:55s} | {img_col} | {per_roi:12.2f} |")
    print(f"batched vs batch 1: {t_b1 / t_img:.1f}x")
    print(f"CPR vs EPnP-RANSAC: {t_pnp / t_cpr:.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
