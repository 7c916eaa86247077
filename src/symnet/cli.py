"""Command-line interface: one thin command per pipeline stage.

Each command parses its arguments and calls one library function (named in its help) that
a user can call from Python too. No logic lives here. Errors in the user's input
(:class:`symnet.bop.BopFormatError`, ``ValueError``, ``FileNotFoundError``) are printed as one
clear line and exit with status 2, never as a traceback (``SYMNET_DEBUG=1`` re-raises them).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def _ids(text: str | None) -> list[int] | None:
    if text is None:
        return None
    try:
        ids = [int(x) for x in text.replace(" ", "").split(",") if x]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated object ids, got {text!r}") from None
    if not ids:  # an empty list selected no object: encode and viz wrote nothing and said it was done
        raise argparse.ArgumentTypeError(f"expected comma-separated object ids (at least one), got {text!r}")
    return ids


def _int_at_least(low: int, what: str):
    """An argparse type: an integer >= ``low``. Checked here because the library takes some of
    these values unchecked (a negative seed fails deep inside numpy's ``default_rng`` without
    naming the option; ``train``'s ``max_steps`` replaces the validated config's)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what} (an integer >= {low}), got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"expected {what} (an integer >= {low}), got {text!r}")
        return value
    return parse


_seed = _int_at_least(0, "a seed")
_steps = _int_at_least(1, "a number of steps")


def _shard(text: str) -> tuple[int, int]:
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected I/N (e.g. 0/4), got {text!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise argparse.ArgumentTypeError(f"shard {text!r}: need 0 <= I < N")
    return i, n


def cmd_synth(a: argparse.Namespace) -> None:
    from symnet.synth import make_dataset

    out = make_dataset(a.out_dir, models_dir=a.models, obj_ids=a.objects, n_train=a.train_images,
                       n_test=a.test_images, seed=a.seed, width=a.width, height=a.height, workers=a.workers)
    print(f"synthetic BOP dataset written to {out}")


def cmd_encode(a: argparse.Namespace) -> None:
    from symnet.encoding import dataset_parts_path, encode_dataset

    if a.parts is not None and a.no_parts:
        raise ValueError("symnet encode: --parts and --no-parts exclude each other")
    parts = None if a.no_parts else a.parts or dataset_parts_path(a.dataset_dir)
    if parts is not None and a.parts is None:
        print(f"parts file: {parts} (the dataset's own; --no-parts ignores it)")
    out = encode_dataset(a.dataset_dir, models_dir_name=a.models_dir, obj_ids=a.objects, bits=a.bits,
                         scheme=a.scheme, parts_path=parts, out_dir=a.out, seed=a.seed,
                         balanced=not a.plain_kmeans)
    print(f"code tables written to {out}")


def cmd_labels(a: argparse.Namespace) -> None:
    from symnet.labels import cache_labels

    out = cache_labels(a.dataset_dir, split=a.split, scheme=a.scheme, code_dir=a.code_dir,
                       workers=a.workers, shard=a.shard, label_mode=a.label_mode)
    print(f"labels cached in {out}")


def cmd_train(a: argparse.Namespace) -> None:
    from symnet.train import train

    out = train(a.dataset_dir, config=a.config, out_dir=a.out, max_steps=a.max_steps, seed=a.seed,
                resume=a.resume, overrides=a.overrides)
    print(f"training run in {out}")


def cmd_predict(a: argparse.Namespace) -> None:
    from symnet.infer import predict, predict_images

    if a.box_seed is not None and not a.box_noise:
        raise ValueError("--box-seed seeds the jitter of --box-noise: give --box-noise F (> 0) with it")
    if a.images is not None:
        if a.camera is None or a.gt_boxes or a.split is not None or a.box_noise:
            raise ValueError("--images needs --camera K.json and --detections or --boxes "
                             "(--gt-boxes, --box-noise and --split are for --dataset)")
        out = predict_images(a.checkpoint, a.images, a.camera, detections=a.detections, boxes=a.boxes,
                             out=a.out, solver=a.solver, batch=a.batch, device=a.device,
                             code_dir=a.code_dir)
    else:
        if a.boxes is not None or a.camera is not None:
            raise ValueError("--boxes and --camera are for --images DIR; with --dataset give "
                             "--detections or --gt-boxes")
        out = predict(a.checkpoint, dataset_dir=a.dataset, split=a.split, detections=a.detections,
                      gt_boxes=a.gt_boxes, box_noise=a.box_noise, box_seed=a.box_seed or 0, out=a.out,
                      solver=a.solver, batch=a.batch, device=a.device, code_dir=a.code_dir)
    print(f"results written to {out}")


def cmd_eval(a: argparse.Namespace) -> None:
    from symnet.eval import evaluate, format_scores

    scores = evaluate(a.results, dataset_dir=a.dataset, split=a.split, models_dir_name=a.models_dir,
                      targets_path=a.targets, out=a.out, skip_invalid_rows=a.skip_invalid_rows)
    print(format_scores(scores))


def cmd_viz_code(a: argparse.Namespace) -> None:
    from symnet.viz import viz_code

    out = viz_code(a.dataset_dir, out_dir=a.out, obj_ids=a.objects, scheme=a.scheme, code_dir=a.code_dir,
                   split=a.split, n_crops=a.crops)
    print(f"pictures written to {out}")


def cmd_viz_overlay(a: argparse.Namespace) -> None:
    from symnet.viz import viz_overlay

    out = viz_overlay(a.results, dataset_dir=a.dataset, split=a.split, out_dir=a.out, max_images=a.max_images)
    print(f"pictures written to {out}")


def cmd_demo(a: argparse.Namespace) -> None:
    from symnet.demo import run_demo

    report = run_demo(out_dir=a.out, minutes=a.minutes, seed=a.seed)
    print(f"demo report: {report}")


def build_parser() -> argparse.ArgumentParser:
    """The ``symnet`` parser, one sub-parser per command. Long on purpose: declarations only, one
    block per command in the README's order, so a command's options read as ``symnet CMD --help``."""
    p = argparse.ArgumentParser(prog="symnet", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("synth", help="write a synthetic BOP dataset (symnet.synth.make_dataset)")
    s.add_argument("out_dir", type=Path)
    s.add_argument("--models", type=Path, default=None, help="BOP models folder (default: built-in procedural objects)")
    s.add_argument("--objects", type=_ids, default=None, help="object ids, e.g. 1,4,5")
    s.add_argument("--train-images", type=int, default=50)
    s.add_argument("--test-images", type=int, default=10)
    s.add_argument("--width", type=int, default=720)
    s.add_argument("--height", type=int, default=540)
    s.add_argument("--seed", type=_seed, default=0)
    s.add_argument("--workers", type=int, default=1,
                   help="processes writing scenes of 25 images (the same bytes for any count)")
    s.set_defaults(func=cmd_synth)

    s = sub.add_parser("encode", help="build SymCode / ZebraPose code tables (symnet.encoding.encode_dataset)")
    s.add_argument("dataset_dir", type=Path)
    s.add_argument("--models-dir", default=None, help="models folder name (default: models, models_cad, models_eval)")
    s.add_argument("--objects", type=_ids, default=None)
    s.add_argument("--bits", type=int, default=16)
    s.add_argument("--scheme", choices=["symcode", "zebrapose"], default="symcode")
    s.add_argument("--parts", type=Path, default=None,
                   help="parts file (JSON) for mixture objects (default: DATASET_DIR/parts.json when present)")
    s.add_argument("--no-parts", action="store_true", help="ignore DATASET_DIR/parts.json")
    s.add_argument("--out", type=Path, default=None)
    s.add_argument("--seed", type=_seed, default=0)
    s.add_argument("--plain-kmeans", action="store_true", help="plain instead of balanced 2-means")
    s.set_defaults(func=cmd_encode)

    s = sub.add_parser("labels", help="cache training labels (symnet.labels.cache_labels)")
    s.add_argument("dataset_dir", type=Path)
    s.add_argument("--split", default="train_pbr")
    s.add_argument("--scheme", choices=["symcode", "zebrapose"], default="symcode")
    s.add_argument("--code-dir", type=Path, default=None)
    s.add_argument("--workers", type=int, default=1)
    s.add_argument("--shard", type=_shard, default=(0, 1), help="I/N: this node's share")
    s.add_argument("--label-mode", choices=["canonical", "vertex"], default="canonical",
                   help="canonical: codes of canonicalised surface points (default); vertex: code of the "
                        "face vertex with the largest barycentric weight")
    s.set_defaults(func=cmd_labels)

    s = sub.add_parser("train", help="train SymNet (symnet.train.train); run under torchrun for DDP")
    s.add_argument("dataset_dir", type=Path)
    s.add_argument("--config", default=None,
                   help="YAML file or a shipped name (cpu_small, tless_pbr); default cpu_small, or on --resume the stored one")
    s.add_argument("--out", type=Path, required=True)
    s.add_argument("--max-steps", type=_steps, default=None)
    s.add_argument("--seed", type=_seed, default=None)
    s.add_argument("--resume", action="store_true")
    s.add_argument("overrides", nargs="*", help="section.key=value")
    s.set_defaults(func=cmd_train)

    s = sub.add_parser("predict", help="poses for detections as a BOP results CSV (symnet.infer.predict)")
    s.add_argument("checkpoint", type=Path)
    g = s.add_mutually_exclusive_group(required=True)
    g.add_argument("--dataset", type=Path, help="a BOP dataset folder")
    g.add_argument("--images", type=Path, help="a folder of your own RGB images (with --camera)")
    s.add_argument("--split", default=None)
    s.add_argument("--camera", type=Path, default=None,
                   help='with --images: K of every image, {"cam_K": [9 numbers]} or {"fx", "fy", "cx", "cy"}')
    g = s.add_mutually_exclusive_group(required=True)
    g.add_argument("--detections", type=Path, help="BOP detections JSON")
    g.add_argument("--gt-boxes", action="store_true", help="with --dataset: the GT visible boxes")
    g.add_argument("--boxes", type=Path,
                   help='with --images: {"NAME.png": [{"obj_id", "bbox": [x, y, w, h], "score"}]}')
    s.add_argument("--box-noise", type=float, default=0.0)
    s.add_argument("--box-seed", type=_seed, default=None, help="seed of --box-noise's jitter (default 0)")
    s.add_argument("--code-dir", type=Path, default=None,
                   help="code tables for --solver epnp-ransac (default: the checkpoint's)")
    s.add_argument("--out", type=Path, required=True)
    s.add_argument("--solver", choices=["cpr", "epnp-ransac"], default="cpr")
    s.add_argument("--batch", type=int, default=32)
    s.add_argument("--device", default="cpu")
    s.set_defaults(func=cmd_predict)

    s = sub.add_parser("eval", help="BOP 2019 scores of a results CSV (symnet.eval.evaluate)")
    s.add_argument("results", type=Path)
    s.add_argument("--dataset", type=Path, required=True)
    s.add_argument("--split", default=None)
    s.add_argument("--models-dir", default=None)
    s.add_argument("--targets", type=Path, default=None)
    s.add_argument("--out", type=Path, default=None)
    s.add_argument("--skip-invalid-rows", action="store_true",
                   help="evaluate the valid rows of a results file with malformed ones (counted, and their "
                        "line numbers listed in the scores' warnings and on stderr); default: stop at the first")
    s.set_defaults(func=cmd_eval)

    s = sub.add_parser("viz", help="pictures")
    vs = s.add_subparsers(dest="what", required=True)
    v = vs.add_parser("code", help="models coloured by code and symmetry class; per-bit code maps (symnet.viz.viz_code)")
    v.add_argument("dataset_dir", type=Path)
    v.add_argument("--out", type=Path, required=True)
    v.add_argument("--objects", type=_ids, default=None)
    v.add_argument("--scheme", choices=["symcode", "zebrapose"], default="symcode")
    v.add_argument("--code-dir", type=Path, default=None)
    v.add_argument("--split", default=None)
    v.add_argument("--crops", type=int, default=2)
    v.set_defaults(func=cmd_viz_code)
    v = vs.add_parser("overlay", help="estimated poses over test images (symnet.viz.viz_overlay)")
    v.add_argument("results", type=Path)
    v.add_argument("--dataset", type=Path, required=True)
    v.add_argument("--split", default=None)
    v.add_argument("--out", type=Path, required=True)
    v.add_argument("--max-images", type=int, default=8)
    v.set_defaults(func=cmd_viz_overlay)

    s = sub.add_parser("demo", help="the whole pipeline on built-in objects (symnet.demo.run_demo)")
    s.add_argument("--out", type=Path, default=Path("demo_out"))
    s.add_argument("--minutes", type=float, default=None, help="training budget (default: whole demo <= 15 min)")
    s.add_argument("--seed", type=_seed, default=0)
    s.set_defaults(func=cmd_demo)
    return p


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The parsed command line (what :func:`main` runs); argparse errors exit with status 2."""
    parser = build_parser()
    # argparse cannot take positionals after options (`train DS --out R optim.lr=1e-3`):
    # collect trailing key=value words into the command's overrides
    args, extra = parser.parse_known_args(argv)
    if extra:
        kv = [x for x in extra if "=" in x and not x.startswith("-")]
        if len(kv) != len(extra) or not hasattr(args, "overrides"):
            parser.error(f"unrecognized arguments: {' '.join(x for x in extra if x not in kv or not hasattr(args, 'overrides'))}")
        args.overrides = list(args.overrides or []) + kv
    return args


def main(argv: list[str] | None = None) -> int:
    from symnet.bop import BopFormatError

    args = parse_args(argv)
    try:
        args.func(args)
    except (BopFormatError, ValueError, OSError, KeyError) as e:  # OSError: a path that is a folder, unwritable, ...
        if os.environ.get("SYMNET_DEBUG"):
            raise
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"symnet {args.command}: error: {msg}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
