"""The learning ladder, rung 0-1: objects rendered alone at a fresh random pose for every
sample, plain grey background, centred, no DZI jitter, no augmentation; rung 2 adds the scene
factors of ``symnet synth`` one at a time (``--background scene``: its procedural backgrounds;
``--occluders``: other instances placed around the target as a synth scene places them;
``--scene-light``: its 1-3 lights, ambient range, colour jitter and pixel noise); rung 3 adds
the demo's training path (``--augment``: DZI jitter of the box and colour augmentation from the
config; ``--full-frame``: the box rendered at the 640x480 image's resolution, then resampled to the
input like a dataset crop, instead of rendering the crop directly at the input size);
``--curriculum N`` trains on rung-1 renders for the first N steps, on the chosen factors after;
``--pool N`` renders N samples once and trains on them (the demo's fixed set of crops, made the
ladder's way).

    python benchmarks/ladder.py --dataset DS --objects 5 --steps 600 --out runs/rung0 [key=value ...]
    python benchmarks/ladder.py --dataset DS --steps 600 --background scene --out runs/rung2_bg
    python benchmarks/ladder.py --dataset DS --steps 3000 --background scene --occluders 2,7 \
        --scene-light --synth-val FRESH_DS --out runs/rung2_all optim.lr=1e-3

Uses the models and SymCode tables of ``--dataset`` (``symnet synth`` + ``symnet encode``).
Every training sample is a new render (the dataset never repeats), validation uses 256 fixed
renders of the same kind with another seed. Prints bit errors, IoU, rotation error and ADD(-S)
per validation step, like ``benchmarks/learning.py``: if codes are not learned here, the fault is
in the model, the loss or the optimisation, not in the data (issue 9's ladder). ``--synth-val DS``
then also validates on the GT-box test crops of a ``symnet synth`` dataset (what the demo is
judged on).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch


class AloneRenders(torch.utils.data.Dataset):
    """Sample k: object ``obj_ids[k % n]`` alone at a random rotation, centred at a random depth.

    The image is rendered directly at the crop's intrinsics (``model.input_size``), the labels
    at ``model.output_size``; the box is the object's projected bounding box padded by
    ``data.dzi_pad`` (no jitter). Scene factors (rung 2): ``background`` "grey" or "scene"
    (``synth.background`` made at the box's size in the 640x480 image, resized to the input
    like a crop); ``occluders`` (lo, hi): that many other instances, drawn and placed as
    ``synth.sample_poses`` places a scene's instances around its centre (here the target);
    ``scene_light``: the lights, ambient, colour jitter and noise of ``synth.render_image``."""

    def __init__(self, root: Path, tables: dict, objects: dict, obj_ids: list[int], cfg, seed: int,
                 length: int = 200_000, z_range: tuple[float, float] = (500.0, 900.0),
                 background: str = "grey", occluders: tuple[int, int] = (0, 0), scene_light: bool = False,
                 augment: bool = False, full_frame: bool = False):
        from symnet.synth import camera_matrix, object_colour

        self.root, self.tables, self.objects, self.obj_ids = root, tables, objects, obj_ids
        self.cfg, self.seed, self.length, self.z_range = cfg, seed, length, z_range
        self.background, self.occluders, self.scene_light = background, occluders, scene_light
        self.augment, self.full_frame = augment, full_frame
        self.radii = {i: float(np.linalg.norm(objects[i].vertices, axis=1).max()) for i in obj_ids}
        self.K = camera_matrix(640, 480)
        self.colours = {i: object_colour(i) for i in obj_ids}  # the objects of `symnet synth`
        self._r = None

    def __len__(self) -> int:
        return self.length

    def set_epoch(self, epoch: int) -> None:  # samples are a function of k only
        pass

    def _renderers(self):
        if self._r is None:
            from symnet import labels as lbl
            from symnet.render import Renderer

            s_in, s_out = self.cfg.model.input_size, self.cfg.model.output_size
            img_r = Renderer(s_in, s_in)
            lab_r = Renderer(s_out, s_out)
            for i in self.obj_ids:
                img_r.add_model(i, self.objects[i].vertices, self.objects[i].faces)
            lbl.add_meshes(lab_r, self.tables, label_mode=self.cfg.data.label_mode)
            self._r = img_r, lab_r
        return self._r

    def __getitem__(self, k: int) -> dict:
        from symnet import geometry
        from symnet import labels as lbl
        from symnet.data import make_sample

        rng = np.random.default_rng((self.seed, int(k)))
        obj_index = int(k) % len(self.obj_ids)
        oid = self.obj_ids[obj_index]
        obj = self.objects[oid]
        R = geometry.random_rotation(rng)
        t = np.array([0.0, 0.0, rng.uniform(*self.z_range)])
        t[:2] = (np.linalg.inv(self.K) @ np.array([320.0, 240.0, 1.0]))[:2] * t[2]
        uv = geometry.project_points(obj.vertices, self.K, R, t)
        lo, hi = uv.min(0), uv.max(0)
        d = self.cfg.data
        center, side = geometry.dzi_box(np.array([lo[0], lo[1], *(hi - lo)]), rng if self.augment else None,
                                        d.dzi_scale, d.dzi_shift, d.dzi_pad)
        s_in, s_out = self.cfg.model.input_size, self.cfg.model.output_size
        img_r, lab_r = self._renderers()
        instances = [(oid, R, t), *self._occluders(rng, oid, t)]
        colours = [self.colours[i] for i, _, _ in instances]
        if self.scene_light:  # as synth.render_image
            light = rng.normal(size=(int(rng.integers(1, 4)), 3))
            light[:, 2] = -np.abs(light[:, 2]) - 0.5
            colours = [np.clip(c + rng.normal(0, 0.04, 3), 0, 1) for c in colours]
            ambient = float(rng.uniform(0.2, 0.45))
        else:
            light, ambient = np.array([[rng.normal(), rng.normal(), -abs(rng.normal()) - 0.5]]), 0.3
        box_px = int(np.clip(round(side), s_in, 640))  # the box's pixels in the 640x480 image
        px = box_px if self.full_frame else s_in
        out = img_r.render(instances, geometry.crop_camera(self.K, center, side, px), width=px, height=px,
                           modes=("mask", "rgb"), light_dirs=light, obj_colors=colours, ambient=ambient)
        img = self._background(rng, box_px, px)
        fg = out.inst_index >= 0
        img[fg] = out.rgb[fg].astype(np.float32) / 255.0
        if self.scene_light:
            img = np.clip(np.round(img * 255 + 2.0 * rng.standard_normal(img.shape)), 0, 255).astype(np.float32) / 255
        if self.full_frame:  # uint8 like a dataset image, resampled to the input like a dataset crop
            img_u8 = np.round(img * 255).astype(np.uint8)
            img = geometry.crop_image(img_u8, np.array([px / 2, px / 2]), px, s_in, "linear").astype(np.float32) / 255
        if self.augment and d.color_aug:  # data.color_aug=false: the DZI jitter alone
            from symnet.data import ColorJitter

            img = ColorJitter.from_config(d).apply(img, rng)
        w = lbl.render_windows(lab_r, self.tables, instances, geometry.crop_camera(self.K, center, side, s_out),
                               s_out, s_out, targets=[0], visib=True, full=True,
                               label_mode=self.cfg.data.label_mode)[0]
        bits = int(next(iter(self.tables.values())).bits)
        from symnet.data import code_centre_lut

        lut = code_centre_lut(self.tables[oid]) if self.cfg.model.xyz_head else None
        return make_sample(img, w["code"], w["amodal"], w["visib"], R, t, self.K, center, side, obj_index, oid,
                           bits, int(self.cfg.model.bits), lut)


    def _occluders(self, rng: np.random.Generator, target_id: int, t_target: np.ndarray) -> list[tuple]:
        """Other instances around the target: ids drawn with repetition, centres placed by
        ``synth.place_centres`` around the target's image point (avoiding the target), rotations
        uniform, as ``synth.sample_poses`` places a scene's instances."""
        from symnet import geometry
        from symnet.synth import place_centres

        n = int(rng.integers(self.occluders[0], self.occluders[1] + 1))
        if n == 0:
            return []
        ids = [int(i) for i in rng.choice(np.asarray(self.obj_ids), size=n, replace=True)]
        uv = geometry.project_points(t_target[None], self.K)[0]  # the target's image point
        ts = place_centres(rng, np.array([self.radii[i] for i in ids]), uv, self.K, 640, 480,
                           self.z_range, placed=[(self.radii[target_id], t_target)])
        return list(zip(ids, geometry.random_rotation(rng, n), ts))

    def _background(self, rng: np.random.Generator, box_px: int, size: int) -> np.ndarray:
        """(size, size, 3) float32 in [0, 1]: grey, or a synth background made at the box's
        ``box_px`` pixels and resized to ``size`` like a crop."""
        if self.background == "grey":
            return np.full((size, size, 3), 0.5, np.float32)
        import cv2

        from symnet.synth import background

        bg = background(rng, box_px, box_px)
        if box_px != size:
            bg = cv2.resize(bg, (size, size), interpolation=cv2.INTER_LINEAR)
        return bg.astype(np.float32) / 255.0


class PooledRenders(torch.utils.data.Dataset):
    """A fixed pool of ``n`` renders of ``renders`` made once, like the demo's pre-rendered crops:
    sample k is render ``k % n`` (DZI jitter, if any, drawn once per render); ``colour`` (a
    ``symnet.data.ColorJitter`` or None) is drawn afresh for every k, as the demo does per epoch."""

    def __init__(self, renders: AloneRenders, n: int, colour, seed: int, length: int = 200_000):
        self.samples = [renders[k] for k in range(n)]
        self.colour, self.seed, self.length = colour, seed, length

    def __len__(self) -> int:
        return self.length

    def set_epoch(self, epoch: int) -> None:  # samples are a function of k only
        pass

    def __getitem__(self, k: int) -> dict:
        s = dict(self.samples[int(k) % len(self.samples)])
        if self.colour is not None:
            img = s["image"].permute(1, 2, 0).numpy().copy()
            img = self.colour.apply(img, np.random.default_rng((self.seed, 1, int(k))))
            s["image"] = torch.from_numpy(img).permute(2, 0, 1).contiguous()
        return s


def switch_to_scene_at(ds: AloneRenders, step: int):
    """A ``symnet.train.Hook``: ``ds`` renders rung 1 (grey background, alone, one light, no
    augmentation) until ``step``, then its own factors (``num_workers`` 0: the loader reads ``ds``)."""
    from symnet.train import Hook

    scene = (ds.background, ds.occluders, ds.scene_light, ds.augment)
    ds.background, ds.occluders, ds.scene_light, ds.augment = "grey", (0, 0), False, False

    class SwitchToScene(Hook):
        def after_step(self, state) -> None:
            if state.step == step:
                ds.background, ds.occluders, ds.scene_light, ds.augment = scene
                print(f"# curriculum: scene factors from step {step + 1}", flush=True)

    return SwitchToScene()


def main(argv: list[str] | None = None) -> int:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from learning import add_common_args, print_curves, print_per_object

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_args(ap, steps=600, val_every=200)
    ap.add_argument("--objects", default=None, help="comma-separated object ids (default: all with tables)")
    ap.add_argument("--background", choices=("grey", "scene"), default="grey")
    ap.add_argument("--occluders", default="0,0", help="LO,HI other instances per sample (synth scenes: 2,7)")
    ap.add_argument("--scene-light", action="store_true")
    ap.add_argument("--augment", action="store_true", help="the config's DZI jitter and colour augmentation")
    ap.add_argument("--curriculum", type=int, default=0,
                    help="train on rung-1 renders (grey, alone, one light) for the first N steps, then on the "
                         "chosen factors (validation always on the chosen factors)")
    ap.add_argument("--full-frame", action="store_true", help="render the box at the 640x480 image's resolution and resample it like a dataset crop")
    ap.add_argument("--pool", type=int, default=0,
                    help="render N samples once and train on them (the colour augmentation of --augment drawn "
                         "per sample), instead of a fresh render for every sample")
    ap.add_argument("--synth-val", type=Path, default=None,
                    help="after training, also validate on the GT-box crops of this dataset's test split (symnet "
                         "synth scenes: what learning.py and the demo are judged on)")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    import roma  # noqa: F401  (before any GL context: see docs/interfaces.md)

    from symnet import bop
    from symnet import labels as lbl
    from symnet.config import load_config
    from symnet.train import fit

    cfg = load_config(a.config, a.overrides)
    cfg.train.max_steps, cfg.train.seed, cfg.train.val_every, cfg.train.max_minutes = a.steps, a.seed, a.val_every, None
    cfg.data.num_workers = 0  # the renderers live in this process
    ids = [int(x) for x in a.objects.split(",")] if a.objects else None
    tables = lbl.load_code_tables(lbl.default_code_dir(a.dataset, cfg.data.scheme), ids, dataset_dir=a.dataset)
    obj_ids = sorted(tables)
    objects = bop.load_object_models(bop.find_models_dir(a.dataset), obj_ids)
    lo, hi = (int(x) for x in a.occluders.split(","))
    scene = {"background": a.background, "occluders": (lo, hi), "scene_light": a.scene_light,
             "full_frame": a.full_frame}
    if a.pool and a.curriculum:
        raise SystemExit("--pool and --curriculum: choose one (a pool is rendered once, with the chosen factors)")
    if a.pool:
        from symnet.config import replace
        from symnet.data import ColorJitter

        colour = ColorJitter.from_config(cfg.data) if a.augment and cfg.data.color_aug else None
        once = AloneRenders(a.dataset, tables, objects, obj_ids, replace(cfg, data={"color_aug": False}),
                            seed=a.seed, augment=a.augment, **scene)
        train_ds = PooledRenders(once, a.pool, colour, a.seed)
    else:
        train_ds = AloneRenders(a.dataset, tables, objects, obj_ids, cfg, seed=a.seed, augment=a.augment, **scene)
    val_ds = AloneRenders(a.dataset, tables, objects, obj_ids, cfg, seed=10_000 + a.seed, **scene)  # no augmentation
    val = [val_ds[i] for i in range(256)]
    hooks = []
    if a.curriculum:
        hooks.append(switch_to_scene_at(train_ds, a.curriculum))
    data = SimpleNamespace(dataset=train_ds, obj_ids=obj_ids, objects=objects, code_dir=None,
                           scheme=cfg.data.scheme, bits=int(next(iter(tables.values())).bits))
    res = fit(data, cfg, a.out, val_crops=val, hooks=hooks)
    print(f"# rung objects {obj_ids}, {scene}, augment {a.augment}, curriculum {a.curriculum}, pool {a.pool}, {' '.join(a.overrides) or 'cpu_small'}, seed {a.seed}")
    print_curves(a.out / "metrics.csv", cfg.model.bits)
    print_per_object(res.model, val, objects, obj_ids)
    if a.synth_val:
        from symnet.data import build_val_crops

        synth_val = build_val_crops(a.synth_val, cfg, progress=False,
                                    code_dir=lbl.default_code_dir(a.dataset, cfg.data.scheme))
        print(f"# synth test crops of {a.synth_val} ({len(synth_val)}):")
        print_per_object(res.model, synth_val, objects, obj_ids)
    return 0


if __name__ == "__main__":
    sys.exit(main())
