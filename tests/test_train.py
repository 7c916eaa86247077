"""Training loop: overfitting, checkpoints, exact kill-and-resume, DDP (torchrun, gloo)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from _synth_crops import sym_rotation_error_deg
from _train_script import tiny_config, tiny_data

from symnet.config import replace
from symnet.train import (
    ResumableBatchSampler,
    cpr_teacher_maps,
    cpr_teacher_probability,
    fit,
    load_checkpoint,
    read_checkpoint,
    train,
)

HERE = Path(__file__).resolve().parent
SCRIPT = HERE / "_train_script.py"
VENV_BIN = Path(sys.executable).parent


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)  # shared machine: avoid oversubscription; also bit-reproducible
    yield
    torch.set_num_threads(n)


def _env() -> dict:
    return {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONHASHSEED": "0"}


def _weights(path: Path) -> dict:
    return read_checkpoint(path)["model"]


def _assert_same_weights(a: dict, b: dict, atol: float = 1e-6) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert torch.allclose(a[k].float(), b[k].float(), atol=atol), k


def test_tiny_model_overfits_eight_crops_symmetry_aware(tmp_path):
    # 250 steps: at 150 one crop of eight was still at 11 degrees on an AMD EPYC (the float order,
    # hence the trajectory, differs between CPUs); 250 bring all eight under 0.1 degrees there
    cfg = tiny_config(250, batch_size=8, log_every=50, ckpt_every=10_000)
    cfg = replace(cfg, optim={"lr": 2e-3, "warmup_steps": 10})
    data = tiny_data(8)
    res = fit(data, cfg, tmp_path / "run")  # about 30 s on one core (250 steps)
    model = res.model.eval()
    b = torch.utils.data.default_collate([data.dataset.samples[i] for i in range(8)])
    with torch.no_grad():
        out = model(b["image"], b["obj_index"], b["box_center"], b["box_size"], b["K"])
    err = sym_rotation_error_deg(out["R"].double().numpy(), b["R"].double().numpy())
    assert err.max() < 5.0, err
    assert (out["t_mm"] - b["t_mm"]).abs().max() < 10.0
    # the run folder has everything a run should
    run = tmp_path / "run"
    assert (run / "config.yaml").read_text().startswith("model:")
    rows = (run / "metrics.csv").read_text().splitlines()
    assert rows[0].startswith("step,epoch,loss") and len(rows) == 1 + 250 // 50
    assert float(rows[-1].split(",")[2]) < float(rows[1].split(",")[2])


def test_optimiser_is_fused_where_torch_has_it_and_falls_back_where_not(monkeypatch):
    """Adam / AdamW get torch's fused kernel; a build whose kernel refuses the device (CPU before torch
    2.4 raises RuntimeError) gets the default loop with the same settings. Both take one update the same."""
    from symnet.train import _optimizer

    cfg = replace(tiny_config(10), optim={"optimizer": "adamw", "lr": 0.01, "weight_decay": 0.1})
    w = [torch.nn.Parameter(torch.linspace(-1, 1, 7)) for _ in range(2)]
    fused = _optimizer(cfg, iter([w[0]]))  # a generator, as model.parameters() is
    real = torch.optim.AdamW

    class NoFused(real):
        def __init__(self, params, fused=None, **kw):
            if fused:
                raise RuntimeError("`fused=True` requires all the params to be CUDA, floating point Tensor")
            super().__init__(params, **kw)

    monkeypatch.setattr(torch.optim, "AdamW", NoFused)
    loop = _optimizer(cfg, iter([w[1]]))
    cpu_fused = tuple(int(v) for v in torch.__version__.split(".")[:2]) >= (2, 4)
    assert bool(fused.defaults.get("fused")) == cpu_fused and not loop.defaults.get("fused")
    assert loop.defaults["lr"] == fused.defaults["lr"] == 0.01 and loop.defaults["weight_decay"] == 0.1
    for p, opt in zip(w, (fused, loop)):
        p.grad = torch.cos(torch.arange(7.0))
        opt.step()
    assert torch.allclose(w[0], w[1], atol=1e-6)


def test_checkpoint_round_trip_and_metadata(tmp_path):
    res = fit(tiny_data(8), tiny_config(4), tmp_path)
    last = tmp_path / "checkpoints" / "last.pt"
    assert (tmp_path / "checkpoints" / "step_0000004.pt").is_file()
    ckpt = torch.load(last, weights_only=True)  # the contract: weights_only loadable
    assert ckpt["step"] == 4 and ckpt["obj_ids"] == [1] and ckpt["bits"] == 8 and ckpt["scheme"] == "symcode"
    model, meta = load_checkpoint(last, "cpu")
    assert meta["cfg"].model.bits == 8 and meta["step"] == 4
    b = torch.utils.data.default_collate([tiny_data(2).dataset.samples[i] for i in range(2)])
    res.model.eval()
    with torch.no_grad():
        args = (b["image"], b["obj_index"], b["box_center"], b["box_size"], b["K"])
        assert torch.allclose(model(*args)["R"], res.model(*args)["R"])
    assert not any(p.name.endswith(".tmp") for p in (tmp_path / "checkpoints").iterdir())


def test_corrupt_or_truncated_checkpoint_is_a_clear_error(tmp_path):
    fit(tiny_data(8), tiny_config(2, ckpt_every=100), tmp_path)
    good = (tmp_path / "checkpoints" / "last.pt").read_bytes()
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(good[: len(good) // 2])
    with pytest.raises(ValueError, match="trunc.pt: cannot read the checkpoint: the file is truncated or corrupt"):
        load_checkpoint(trunc)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00garbage" * 100)
    with pytest.raises(ValueError, match="junk.pt.*truncated or corrupt"):
        load_checkpoint(junk)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(ValueError, match="other.pt: not a SymNet checkpoint"):
        load_checkpoint(other)
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_checkpoint(tmp_path / "missing.pt")
    # a checkpoint of the camera-dependent SITE depth is refused, not decoded wrong
    old = torch.load(tmp_path / "checkpoints" / "last.pt", weights_only=True)
    del old["site_depth"]
    torch.save(old, tmp_path / "old.pt")
    with pytest.raises(ValueError, match="old.pt: the checkpoint's pose head regresses the depth as t_z \\* box / S_out"):
        load_checkpoint(tmp_path / "old.pt")


def test_batch_order_is_a_function_of_step_and_ranks_are_disjoint():
    full = ResumableBatchSampler(20, 3, 1, 0, seed=5)
    it = iter(full)
    first = [next(it) for _ in range(10)]
    later = iter(ResumableBatchSampler(20, 3, 1, 0, seed=5, start_step=4))
    assert [next(later) for _ in range(6)] == first[4:]
    assert all(k // 20 == s // 6 for s, batch in enumerate(first) for k in batch)  # epoch = step // 6
    r0 = iter(ResumableBatchSampler(20, 2, 2, 0, seed=5))
    r1 = iter(ResumableBatchSampler(20, 2, 2, 1, seed=5))
    a = sum((next(r0) for _ in range(5)), [])
    b = sum((next(r1) for _ in range(5)), [])
    assert not set(a) & set(b) and len(set(a) | set(b)) == 20
    with pytest.raises(ValueError, match="lower train.batch_size"):
        ResumableBatchSampler(5, 8, 1, 0, seed=0)


def _resume_and_compare(ref: Path, killed: Path, steps: int) -> subprocess.CompletedProcess:
    r = subprocess.run([sys.executable, str(SCRIPT), str(killed), str(steps), "--resume"], check=True,
                       env=_env(), capture_output=True, text=True, timeout=300)
    a = read_checkpoint(ref / "checkpoints" / "last.pt")
    b = read_checkpoint(killed / "checkpoints" / "last.pt")
    assert a["step"] == b["step"] == steps
    _assert_same_weights(a["model"], b["model"])
    for sa, sb in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values()):
        assert torch.allclose(sa["exp_avg"], sb["exp_avg"], atol=1e-6)
    # metrics were continued, not duplicated
    steps_logged = [int(r.split(",")[0]) for r in (killed / "metrics.csv").read_text().splitlines()[1:]]
    assert steps_logged == sorted(set(steps_logged)) and steps_logged[-1] == steps
    return r


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    ref = tmp_path_factory.mktemp("ref")
    subprocess.run([sys.executable, str(SCRIPT), str(ref), "12"], check=True, env=_env(),
                   capture_output=True, timeout=300)
    return ref


@pytest.mark.parametrize("kill_after", [6, 8])
def test_sigkill_and_resume_reaches_the_uninterrupted_weights(tmp_path, reference_run, kill_after):
    """SIGKILL mid-interval (after step 6: resume from step 4) and right after a checkpoint
    (step 8); the kill instant is signalled by the training itself, not timed."""
    steps, killed = 12, tmp_path / "killed"
    p = subprocess.run([sys.executable, str(SCRIPT), str(killed), str(steps), "--kill-after-step", str(kill_after)],
                       env=_env(), capture_output=True, timeout=300)
    assert p.returncode == -signal.SIGKILL
    ckpts = killed / "checkpoints"
    assert read_checkpoint(ckpts / "last.pt")["step"] == 4 * (kill_after // 4)
    assert not (ckpts / f"step_{steps:07d}.pt").exists()
    _resume_and_compare(reference_run, killed, steps)


def test_resume_after_a_kill_between_the_two_checkpoint_writes(tmp_path, reference_run):
    """Every instant of a checkpoint is safe: a run whose last.pt is missing (or unreadable)
    resumes from its newest readable step file and says so."""
    steps, killed = 12, tmp_path / "killed"
    p = subprocess.run([sys.executable, str(SCRIPT), str(killed), str(steps), "--kill-after-step", "9"],
                       env=_env(), capture_output=True, timeout=300)
    assert p.returncode == -signal.SIGKILL
    ckpts = killed / "checkpoints"
    (ckpts / "last.pt").unlink()  # the state a kill between "step file" and "last.pt" would leave
    r = _resume_and_compare(reference_run, killed, steps)
    assert "resuming from" in r.stderr and "step_0000008.pt" in r.stderr
    # an unreadable newer file is reported and skipped
    (ckpts / "step_0000016.pt").write_bytes(b"torn")
    from symnet.train import find_resume_checkpoint

    path, ckpt = find_resume_checkpoint(ckpts)
    assert path.name == "last.pt" and ckpt["step"] == steps


def test_resume_refuses_changed_settings_but_takes_safe_ones(tmp_path):
    from symnet.train import resume_config

    stored = tiny_config(8)
    cfg = resume_config(stored, replace(stored, train={"max_steps": 20}), "run")
    assert cfg.train.max_steps == 20
    with pytest.raises(ValueError, match=r"optim.lr: 0.001 in the run, 0.01 asked.*train.seed"):
        resume_config(stored, replace(stored, optim={"lr": 1e-2}, train={"seed": 9}), "run")


def test_non_finite_loss_stops_with_the_step_and_term(tmp_path):
    from symnet.train import Hook

    class PoisonLr(Hook):  # an absurd LR makes the loss blow up within a few steps
        def after_step(self, state):
            if state.step == 2:
                for g in state.optimizer.param_groups:
                    g["lr"] = 1e30

    cfg = tiny_config(40, ckpt_every=2)
    with pytest.raises(FloatingPointError, match=r"step \d+: non-finite loss \(.*(nan|inf)"):
        fit(tiny_data(8), replace(cfg, optim={"grad_clip": 0.0, "warmup_steps": 0}), tmp_path, hooks=[PoisonLr()])
    w = read_checkpoint(tmp_path / "checkpoints" / "last.pt")["model"]
    assert all(torch.isfinite(v).all() for v in w.values() if v.is_floating_point())


def test_torchrun_two_processes_keep_identical_weights(tmp_path):
    torchrun = VENV_BIN / "torchrun"
    if not torchrun.exists():
        pytest.skip("torchrun not installed beside the interpreter")
    r = subprocess.run([str(torchrun), "--standalone", "--nproc_per_node", "2", str(SCRIPT), str(tmp_path), "6",
                        "--dump-rank-weights"], env=_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    w0 = torch.load(tmp_path / "rank0.pt", weights_only=True)
    w1 = torch.load(tmp_path / "rank1.pt", weights_only=True)
    _assert_same_weights(w0, w1, atol=0.0)
    start = read_checkpoint(tmp_path / "checkpoints" / "step_0000004.pt")["model"]
    assert any(not torch.equal(start[k], w0[k]) for k in w0 if w0[k].is_floating_point())  # it trained
    # only rank 0 writes: one metrics file, rows with the global sample rate
    assert (tmp_path / "metrics.csv").read_text().count("\n") == 1 + 3


def test_torchrun_validation_between_logged_steps_keeps_the_ranks_in_step(tmp_path):
    """Only rank 0 validates; a validation on a step that is not logged (val_every 3, log_every 2) gets
    a row of its own, and no rank enters the metrics reduction alone (it hung or crossed the gradient
    all-reduce before)."""
    import csv

    torchrun = VENV_BIN / "torchrun"
    if not torchrun.exists():
        pytest.skip("torchrun not installed beside the interpreter")
    r = subprocess.run([str(torchrun), "--standalone", "--nproc_per_node", "2", str(SCRIPT), str(tmp_path), "6",
                        "--val-every", "3"], env=_env(), capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = list(csv.DictReader(open(tmp_path / "metrics.csv")))
    assert [int(r["step"]) for r in rows] == [2, 3, 4, 6]
    assert rows[1]["train_bit_err_1"] == "" and 0.0 <= float(rows[1]["val_bit_err_1"]) <= 1.0
    assert all(0.0 <= float(r["train_bit_err_1"]) <= 1.0 for r in (rows[0], rows[2], rows[3]))
    assert rows[3]["val_bit_err_1"] != ""


def test_max_minutes_stops_on_wall_time(tmp_path):
    res = fit(tiny_data(8), tiny_config(1000, max_minutes=0.0, ckpt_every=100), tmp_path)
    assert res.stopped_on_time and res.step == 1
    assert read_checkpoint(tmp_path / "checkpoints" / "last.pt")["step"] == 1


def test_dataset_without_code_tables_says_run_symnet_encode(tmp_path):
    ds = tmp_path / "ds"
    (ds / "models").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="symnet encode"):
        train(ds, config="cpu_small", out_dir=tmp_path / "run", max_steps=1)


def test_existing_run_needs_resume(tmp_path):
    fit(tiny_data(8), tiny_config(1, ckpt_every=100), tmp_path)
    with pytest.raises(ValueError, match="--resume"):
        train(tmp_path / "nowhere", config="cpu_small", out_dir=tmp_path, max_steps=1)


def test_errors_are_reported_for_tiny_datasets(tmp_path):
    with pytest.raises(ValueError, match="fewer than one batch"):
        fit(tiny_data(2), tiny_config(1, batch_size=4), tmp_path)


def test_cli_takes_overrides_after_options(tmp_path, capsys):
    from symnet.cli import main

    (tmp_path / "ds").mkdir()
    rc = main(["train", str(tmp_path / "ds"), "--out", str(tmp_path / "run"), "--max-steps", "1", "optim.nope=1"])
    assert rc == 2 and "unknown key optim.nope" in capsys.readouterr().err
    rc = main(["train", str(tmp_path / "ds"), "--out", str(tmp_path / "run"), "optim.lr=1e-3"])
    assert rc == 2 and "symnet encode" in capsys.readouterr().err


def test_cpr_teacher_draw_is_a_function_of_seed_step_and_rank():
    b, so = 4000, 4
    batch = {"obj_index": torch.zeros(b, dtype=torch.int64), "mask_visib": torch.ones(b, so, so),
             "mask_amodal": torch.ones(b, so, so), "code_bits": torch.zeros(b, 3, so, so)}
    assert cpr_teacher_maps(batch, 0.0, seed=0, step=5, rank=0) is None
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="loss.cpr_gt_maps must be a probability"):
            cpr_teacher_maps(batch, bad, seed=0, step=5, rank=0)
    maps, use = cpr_teacher_maps(batch, 0.3, seed=0, step=5, rank=0)
    assert maps.shape == (b, 5, so, so) and use.dtype == torch.bool and use.shape == (b,)
    assert abs(use.float().mean().item() - 0.3) < 0.03
    # a resumed run draws the same at the same step; other steps, seeds and ranks draw otherwise
    assert torch.equal(use, cpr_teacher_maps(batch, 0.3, seed=0, step=5, rank=0)[1])
    for other in ({"seed": 1, "step": 5, "rank": 0}, {"seed": 0, "step": 6, "rank": 0}, {"seed": 0, "step": 5, "rank": 1}):
        assert not torch.equal(use, cpr_teacher_maps(batch, 0.3, **other)[1]), other


def test_cpr_teacher_maps_blur_the_gt_maps_and_check_the_sigma():
    from symnet.config import load_config, validate_config
    from symnet.model.net import blur_maps, gt_cpr_maps

    g = torch.Generator().manual_seed(0)
    so = 12
    batch = {"obj_index": torch.zeros(5, dtype=torch.int64), "mask_visib": (torch.rand(5, so, so, generator=g) > 0.5).float(),
             "mask_amodal": torch.ones(5, so, so), "code_bits": (torch.rand(5, 2, so, so, generator=g) > 0.5).float()}
    sharp, use = cpr_teacher_maps(batch, 0.5, seed=0, step=3, rank=0)
    assert torch.equal(sharp, gt_cpr_maps(batch))
    soft, use_soft = cpr_teacher_maps(batch, 0.5, seed=0, step=3, rank=0, blur_sigma_px=0.8)
    assert torch.equal(use, use_soft) and torch.equal(soft, blur_maps(gt_cpr_maps(batch), 0.8))
    assert 0 < soft[:, 0].min() < soft[:, 0].max() < 1  # soft edges, not 0/1
    with pytest.raises(ValueError, match="loss.cpr_gt_maps_blur must be a finite number >= 0, got -1"):
        cpr_teacher_maps(batch, 0.5, seed=0, step=3, rank=0, blur_sigma_px=-1.0)
    assert load_config("cpu_small", ["loss.cpr_gt_maps_blur=0.7"]).loss.cpr_gt_maps_blur == 0.7
    with pytest.raises(ValueError, match="loss.cpr_gt_maps_blur must be a finite number >= 0"):
        validate_config(load_config("cpu_small", ["loss.cpr_gt_maps_blur=-0.2"]))


def test_cpr_teacher_maps_of_the_visible_region_keep_the_prediction_where_the_image_shows_nothing():
    g = torch.Generator().manual_seed(1)
    b, so, d = 64, 6, 3
    batch = {"obj_index": torch.zeros(b, dtype=torch.int64), "mask_visib": (torch.rand(b, so, so, generator=g) > 0.4).float(),
             "mask_amodal": torch.ones(b, so, so), "code_bits": (torch.rand(b, d, so, so, generator=g) > 0.5).float()}
    maps, per_sample = cpr_teacher_maps(batch, 0.5, seed=0, step=7, rank=0)
    maps_v, use = cpr_teacher_maps(batch, 0.5, seed=0, step=7, rank=0, region="visible")
    assert torch.equal(maps, maps_v) and use.shape == (b, 2 + d, so, so) and use.dtype == torch.bool
    shown = batch["mask_visib"] > 0.5
    for i in range(b):  # the same samples are chosen; in them the visible mask and the shown pixels' bits
        assert torch.equal(use[i, 0], per_sample[i].expand(so, so)) and not use[i, 1].any()
        for k in range(d):
            assert torch.equal(use[i, 2 + k], shown[i] & per_sample[i])
    with pytest.raises(ValueError, match="cpr_teacher_maps: loss.cpr_gt_maps_region='amodal' is not an allowed value; allowed: all, visible"):
        cpr_teacher_maps(batch, 0.5, seed=0, step=7, rank=0, region="amodal")


def test_cpr_teacher_probability_is_linear_from_start_to_end():
    assert cpr_teacher_probability(0.8, None, step=500, total=1000) == 0.8
    ps = [cpr_teacher_probability(1.0, 0.5, s, 101) for s in range(101)]
    assert ps[0] == 1.0 and ps[-1] == pytest.approx(0.5) and ps[50] == pytest.approx(0.75)
    assert all(b < a for a, b in zip(ps, ps[1:]))  # strictly down, evenly
    assert max(abs((a - b) - 0.005) for a, b in zip(ps, ps[1:])) < 1e-12
    assert cpr_teacher_probability(0.2, 0.6, 5000, 101) == pytest.approx(0.6)  # held past the horizon
    with pytest.raises(ValueError, match="loss.cpr_gt_maps_end must be a probability in \\[0, 1\\], got 1.5"):
        cpr_teacher_probability(1.0, 1.5, 0, 10)
    from symnet.config import load_config, validate_config

    cfg = load_config("cpu_small", ["loss.cpr_gt_maps_end=0.5"])
    assert cfg.loss.cpr_gt_maps_end == 0.5 and load_config("cpu_small").loss.cpr_gt_maps_end is None
    with pytest.raises(ValueError, match="loss.cpr_gt_maps_end must be a probability"):
        validate_config(load_config("cpu_small", ["loss.cpr_gt_maps_end=2"]))


def test_ema_update_is_the_convex_combination_and_copies_counts():
    from symnet.train import ema_decay_at, ema_update

    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4))
    average = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4))
    model.train()(torch.randn(8, 3))  # moves the running statistics and counts the batch
    before = {k: v.clone() for k, v in average.state_dict().items()}
    ema_update(average, model, 0.75)
    for k, v in average.state_dict().items():
        m = model.state_dict()[k]
        want = 0.75 * before[k] + 0.25 * m if v.is_floating_point() else m
        assert torch.allclose(v, want, atol=1e-7) and v.dtype == before[k].dtype, k
    assert int(average[1].num_batches_tracked) == 1
    # the warm-up of the decay: (1 + n) / (10 + n) until it reaches the asked decay
    assert ema_decay_at(0.998, 1) == pytest.approx(2 / 11)
    assert ema_decay_at(0.998, 10**6) == 0.998 and ema_decay_at(0.0, 5) == 0.0


def test_ema_run_keeps_the_average_resumes_exactly_and_predicts_with_it(tmp_path):
    """With train.ema_decay the checkpoints hold the average beside the weights; a run stopped
    at step 4 and resumed reaches the average of an uninterrupted run; load_checkpoint (predict)
    and FitResult.model give the average."""
    from symnet.train import Hook

    class StopAt4(Hook):
        def after_step(self, state) -> None:
            if state.step == 4:
                state.stop = "test stop at 4"

    cfg = tiny_config(8, ema_decay=0.9)
    ref = fit(tiny_data(8), cfg, tmp_path / "ref")
    fit(tiny_data(8), cfg, tmp_path / "cut", hooks=[StopAt4()])
    assert read_checkpoint(tmp_path / "cut" / "checkpoints" / "last.pt")["step"] == 4
    fit(tiny_data(8), cfg, tmp_path / "cut", resume=True)
    a = read_checkpoint(tmp_path / "ref" / "checkpoints" / "last.pt")
    b = read_checkpoint(tmp_path / "cut" / "checkpoints" / "last.pt")
    _assert_same_weights(a["ema"], b["ema"])
    _assert_same_weights(a["model"], b["model"])
    assert any(not torch.allclose(a["ema"][k].float(), a["model"][k].float()) for k in a["model"])
    model, _ = load_checkpoint(tmp_path / "ref" / "checkpoints" / "last.pt")
    _assert_same_weights(model.state_dict(), a["ema"], atol=0.0)
    _assert_same_weights(ref.model.state_dict(), a["ema"], atol=0.0)
    with pytest.raises(ValueError, match=r"train.ema_decay must be in \[0, 1\) or null \(off\), got 1.0"):
        replace(cfg, train={"ema_decay": 1.0})
    assert replace(cfg, train={"ema_decay": None}).train.ema_decay is None


def test_bit_errors_and_iou_are_exact_on_constructed_maps():
    from symnet.train import batch_bit_errors, mask_iou

    g = torch.Generator().manual_seed(0)
    bits = (torch.rand(3, 4, 8, 8, generator=g) > 0.5).float()
    mask = torch.zeros(3, 8, 8)
    mask[:, 2:6, 2:6] = 1
    logits = (bits * 2 - 1) * 5.0
    assert torch.equal(batch_bit_errors(logits, bits, mask), torch.zeros(4))
    flipped = logits.clone()
    flipped[:, 1] *= -1  # bit 2 always wrong
    flipped[:, 3, :, :4] *= -1  # bit 4 wrong on the left half: half the masked pixels
    e = batch_bit_errors(flipped, bits, mask)
    assert torch.allclose(e, torch.tensor([0.0, 1.0, 0.0, 0.5]))
    pred = torch.full((3, 1, 8, 8), -1.0)
    pred[:, :, 2:6, 2:4] = 1.0  # half of the target, nothing outside it
    assert torch.allclose(mask_iou(pred, mask), torch.full((3,), 0.5))


def test_validation_rows_land_in_metrics_csv(tmp_path):
    import csv

    from symnet.train import validate

    data = tiny_data(8)
    val = [data.dataset.samples[i] for i in range(6)]
    cfg = tiny_config(6, val_every=3, log_every=2, ckpt_every=100)
    res = fit(data, cfg, tmp_path, val_crops=val)
    rows = list(csv.DictReader(open(tmp_path / "metrics.csv")))
    val_rows = [r for r in rows if r["val_bit_err_1"]]
    assert [int(r["step"]) for r in val_rows] == [3, 6]
    assert [int(r["step"]) for r in rows] == [2, 3, 4, 6]  # log rows plus the validation step 3
    assert rows[1]["train_bit_err_1"] == "" and rows[1]["loss"] == ""  # a validation-only row between logs
    for r in val_rows:
        for k in ("val_amodal_iou", "val_bit_err_8", "val_bit_err_1_visib", "val_adds_recall"):
            assert 0.0 <= float(r[k]) <= 1.0, k
        assert 0.0 <= float(r["val_rot_err_med_deg"]) <= 180.0
        assert r["val_adds_recall_discrete"] != "" or r["val_adds_recall_none"] != "" or \
            r["val_adds_recall_continuous"] != ""
    assert all(0.0 <= float(r["train_bit_err_1"]) <= 1.0 for r in rows if int(r["step"]) != 3)
    # the last row's figures are those of the returned model, and validation is repeatable
    a = validate(res.model, val, data.objects, data.obj_ids)
    assert a == validate(res.model, val, data.objects, data.obj_ids)
    assert abs(a["bit_err_1"] - float(val_rows[-1]["val_bit_err_1"])) < 1e-6
    assert float(val_rows[-1]["val_t_z_err_med_diam"]) == pytest.approx(a["t_z_err_med_diam"], abs=1e-6)


def test_a_run_stopped_on_a_logged_step_still_writes_its_final_validation(tmp_path):
    """A stop (time budget, a refitted horizon) on a step whose row was already written: the end-of-run
    validation gets a row of its own instead of being dropped with no training step to average."""
    import csv

    from symnet.train import Hook

    class StopAt(Hook):
        def after_step(self, state):
            if state.step == 4:
                state.stop = "stopped at step 4"

    data = tiny_data(8)
    val = [data.dataset.samples[i] for i in range(6)]
    fit(data, tiny_config(10, val_every=100, log_every=2, ckpt_every=100), tmp_path, val_crops=val, hooks=[StopAt()])
    rows = list(csv.DictReader(open(tmp_path / "metrics.csv")))
    assert [int(r["step"]) for r in rows] == [2, 4, 4]
    assert rows[1]["val_bit_err_1"] == "" and rows[1]["train_bit_err_1"] != ""
    assert 0.0 <= float(rows[2]["val_bit_err_1"]) <= 1.0 and rows[2]["train_bit_err_1"] == "" and rows[2]["loss"] == ""


def test_metrics_rows_give_the_gradient_norm_before_clipping(tmp_path):
    """grad_norm is the total gradient norm of the step before clipping (a hook's own sum of squares
    over the parameters' gradients where the clip does not bite), grad_clipped the share of steps
    whose norm exceeded optim.grad_clip; both empty without clipping."""
    import csv

    from symnet.train import Hook

    class GradNorm(Hook):
        def __init__(self):
            self.norms = []

        def after_step(self, state):
            grads = [p.grad.detach().double().pow(2).sum() for p in state.model.parameters() if p.grad is not None]
            self.norms.append(float(torch.stack(grads).sum().sqrt()))

    def rows(clip: float, name: str, hook: Hook | None = None) -> list[dict]:
        cfg = replace(tiny_config(3, log_every=1), optim={"grad_clip": clip})
        fit(tiny_data(8), cfg, tmp_path / name, hooks=[hook] if hook else None)
        return list(csv.DictReader(open(tmp_path / name / "metrics.csv")))

    loose = GradNorm()
    free = rows(1e9, "loose", loose)
    assert [float(r["grad_norm"]) for r in free] == pytest.approx(loose.norms, rel=1e-4)
    assert all(float(r["grad_clipped"]) == 0.0 for r in free)
    tight = GradNorm()
    clipped = rows(1e-3, "tight", tight)
    assert all(float(r["grad_clipped"]) == 1.0 and float(r["grad_norm"]) > 1e-2 for r in clipped)
    assert tight.norms == pytest.approx([1e-3] * 3, rel=1e-3)  # what the optimiser got: the clipped norm
    assert all(r["grad_norm"] == "" and r["grad_clipped"] == "" for r in rows(0.0, "off"))


def test_validation_translation_errors_are_medians_in_diameters():
    """A model whose translation is one fixed point: validate's depth and lateral errors are the
    medians over the crops of |t_z - t_z_gt| and |t_xy - t_xy_gt|, in object diameters."""
    from symnet.model import build_model
    from symnet.train import validate

    class FixedTranslation(torch.nn.Module):
        def __init__(self, net, t_mm):
            super().__init__()
            self.net, self.t_mm = net, t_mm

        def forward(self, image, *args):
            return {**self.net(image, *args), "t_mm": self.t_mm.expand(image.shape[0], 3)}

    data = tiny_data(8)
    val = [data.dataset.samples[i] for i in range(7)]
    t_mm = torch.tensor([10.0, -20.0, 700.0])
    model = FixedTranslation(build_model(tiny_config(1).model, [1]), t_mm)
    res = validate(model, val, data.objects, data.obj_ids, batch_size=3)
    dt = (t_mm - torch.stack([c["t_mm"] for c in val]).float()) / data.objects[1].diameter
    assert res["t_z_err_med_diam"] == pytest.approx(float(dt[:, 2].abs().median()), rel=1e-6)
    assert res["t_xy_err_med_diam"] == pytest.approx(float(dt[:, :2].norm(dim=-1).median()), rel=1e-6)


def test_pose_errors_of_a_shifted_gt_pose():
    """The GT rotation with t shifted by (0.3, 0.4, 0.2) object diameters: rotation error 0, lateral
    error 0.5 d, depth error 0.2 d, and ADD-S at most |shift| for every crop; the same object
    declared asymmetric gets ADD = |shift| exactly."""
    import math

    from _synth_crops import BoxObject

    from symnet.train import pose_errors

    class AsymmetricBox(BoxObject):
        symmetry_type = "none"

    data = tiny_data(8)
    b = torch.utils.data.default_collate([data.dataset.samples[i] for i in range(5)])
    diam = torch.tensor([data.objects[data.obj_ids[int(i)]].diameter for i in b["obj_index"]], dtype=torch.float64)
    shift = torch.tensor([0.3, 0.4, 0.2], dtype=torch.float64)
    sym_R = {o: data.objects[o].sym_transforms(math.radians(1.0))[0] for o in data.obj_ids}
    e = pose_errors(b["R"], b["t_mm"].double() + diam[:, None] * shift, b, data.objects, data.obj_ids, sym_R)
    assert e.rot_deg == pytest.approx(np.zeros(5), abs=0.05)  # arccos near 1 of float32 rotations
    assert e.t_xy_rel == pytest.approx(np.full(5, 0.5), rel=1e-5)
    assert e.t_z_rel == pytest.approx(np.full(5, 0.2), rel=1e-5)
    norm = float(shift.norm())
    assert list(e.sym_type) == ["discrete"] * 5
    assert np.all(e.add_rel <= norm * (1 + 1e-6))
    e_asym = pose_errors(b["R"], b["t_mm"].double() + diam[:, None] * shift, b, {1: AsymmetricBox()}, [1], sym_R)
    assert list(e_asym.sym_type) == ["none"] * 5
    assert e_asym.add_rel == pytest.approx(np.full(5, norm), rel=1e-5)


@pytest.fixture
def one_second_per_step(monkeypatch):
    """A hook that advances symnet.train's clock (time.monotonic, patched) by 1 s after every step."""
    import symnet.train as train_mod

    clock = [0.0]
    monkeypatch.setattr(train_mod.time, "monotonic", lambda: clock[0])

    class Tick(train_mod.Hook):
        def after_step(self, state) -> None:
            clock[0] += 1.0

    return Tick()


def test_schedule_span_minutes_fits_the_cosine_to_the_time_budget(tmp_path, one_second_per_step):
    """With a clock that advances 1 s per step, 1 minute and warm-up 20: the hook times steps
    5-20 (1 s/step) and fits 20 + int(0.97 * (60 - 19)) = 59 steps; the run ends there on its
    schedule (LR annealed to 0), not on time, with the weights of a run asked for 59 steps."""
    cfg = replace(tiny_config(1000, max_minutes=1.0, schedule_span="minutes", ckpt_every=1000),
                  optim={"warmup_steps": 20})
    res = fit(tiny_data(8), cfg, tmp_path / "fitted", hooks=[one_second_per_step])
    assert res.step == 59 and not res.stopped_on_time
    ckpt = read_checkpoint(tmp_path / "fitted" / "checkpoints" / "last.pt")
    assert ckpt["config"]["train"]["max_steps"] == 59  # a resumed run keeps the fitted horizon
    assert ckpt["optimizer"]["param_groups"][0]["lr"] == pytest.approx(0.0, abs=1e-12)

    plain = replace(tiny_config(59, ckpt_every=1000), optim={"warmup_steps": 20})
    fit(tiny_data(8), plain, tmp_path / "plain")
    _assert_same_weights(ckpt["model"], _weights(tmp_path / "plain" / "checkpoints" / "last.pt"), atol=0.0)


def _drive_schedule_hook(monkeypatch, seconds_per_step, max_minutes: float, **hook_kw):
    """Run ScheduleToBudgetHook alone over a fake loop: step s takes ``seconds_per_step(s)``
    seconds of a patched clock. Returns (the horizon it left, the clock when the loop ended on
    that horizon or on the budget, the horizons it set)."""
    from types import SimpleNamespace

    import symnet.train as train_mod
    from symnet.train import DistInfo, ScheduleToBudgetHook, lr_lambda_factory

    clock = [0.0]
    monkeypatch.setattr(train_mod.time, "monotonic", lambda: clock[0])
    cfg = replace(tiny_config(100_000, max_minutes=max_minutes, schedule_span="minutes"), optim={"warmup_steps": 20})
    opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda_factory(20, 100_000, "cosine"))
    state = SimpleNamespace(cfg=cfg, scheduler=sched, total=100_000, start=0, step=0, schedule_anchor=None,
                            dinfo=DistInfo(rank=0, world=1, local_rank=0), device=torch.device("cpu"))
    hook = ScheduleToBudgetHook(max_minutes, last=20, **hook_kw)
    hook.before_train(state)
    horizons = []
    while state.step < state.total and clock[0] <= 60.0 * max_minutes:
        clock[0] += seconds_per_step(state.step)
        state.step += 1
        before = state.total
        hook.after_step(state)
        if state.total != before:
            horizons.append(state.total)
    return state.total, clock[0], horizons


def test_schedule_span_minutes_refits_the_horizon_when_the_steps_speed_up(monkeypatch):
    """The first 20 steps take 1 s, the rest 0.25 s, 10 minutes in all: the fit inside the
    warm-up predicts 582 steps (done after 160 s, 440 s unused); the refits at 10% and 25% of
    the horizon in force move it up until the run ends annealed and close to the budget."""
    def speed_up(step):
        return 1.0 if step < 20 else 0.25

    total, clock, horizons = _drive_schedule_hook(monkeypatch, speed_up, 10.0, refit_fractions=())
    assert horizons == [20 + int(0.97 * (600 - 20) / 1.0)] and clock == pytest.approx(20 + (582 - 20) * 0.25)
    total, clock, horizons = _drive_schedule_hook(monkeypatch, speed_up, 10.0)
    assert len(horizons) >= 2 and horizons[0] == 582 and horizons == sorted(horizons)
    assert total == horizons[-1] and 0.85 * 600 < clock <= 600  # ended on its schedule, within the budget


def test_schedule_span_minutes_refits_once_per_fraction(monkeypatch):
    """A refit that moves the horizon up moves the 10% mark past the step it fired at; the mark
    must not fire again on the next few dozen steps (the demo of 2026-12-21 refitted at steps 739
    and 788 and kept the noisy 49-step estimate). The first fit, then one per fraction."""
    from symnet.train import ScheduleToBudgetHook

    fits = []
    fit_once = ScheduleToBudgetHook._fit
    monkeypatch.setattr(ScheduleToBudgetHook, "_fit",
                        lambda self, state, first_fit: (fits.append(state.step), fit_once(self, state, first_fit))[1])
    _drive_schedule_hook(monkeypatch, lambda step: 1.0 if step < 20 else 0.25, 10.0)
    # the warm-up fit (582 steps), 10% of 582, then each later fraction of the horizon in force, once
    assert fits[:2] == [20, 58] and len(fits) == 1 + len(ScheduleToBudgetHook(10.0).refit_fractions)
    assert fits == sorted(set(fits))


def test_schedule_progress_goes_on_from_an_anchor_to_the_new_horizon():
    from symnet.train import lr_lambda_factory, schedule_progress

    old = lr_lambda_factory(10, 110, "cosine")
    assert old(60) == pytest.approx(0.5) and old(110) == 0.0 and old(5) == pytest.approx(0.6)  # warm-up: 6/10
    assert schedule_progress(60, 10, 110) == pytest.approx(0.5)
    anchor = (60, schedule_progress(60, 10, 110))
    new = lr_lambda_factory(10, 260, "cosine", anchor)  # the refit at step 60 moved the horizon to 260
    assert new(60) == pytest.approx(old(60), abs=1e-12) and new(260) == 0.0 and new(400) == 0.0
    assert schedule_progress(160, 10, 260, anchor) == pytest.approx(0.75)  # halfway from 0.5 to 1
    factors = [new(s) for s in range(60, 261)]
    assert all(a >= b for a, b in zip(factors, factors[1:]))
    assert schedule_progress(60, 10, 61, anchor) < schedule_progress(61, 10, 61, anchor) == 1.0  # cut short


def test_schedule_span_minutes_refits_keep_the_lr_continuous(monkeypatch):
    """Each refit after the warm-up (the speed-up run: the horizon moves from 582 to ~2,300) leaves
    the LR factor of the step it fires at unchanged and anchors the cosine there."""
    from symnet.train import ScheduleToBudgetHook

    jumps, anchors = [], []
    fit_once = ScheduleToBudgetHook._fit

    def checked_fit(self, state, first_fit):
        before = state.scheduler.lr_lambdas[0](state.step)
        fit_once(self, state, first_fit)
        jumps.append(abs(state.scheduler.lr_lambdas[0](state.step) - before))
        anchors.append(state.schedule_anchor)

    monkeypatch.setattr(ScheduleToBudgetHook, "_fit", checked_fit)
    total, clock, horizons = _drive_schedule_hook(monkeypatch, lambda step: 1.0 if step < 20 else 0.25, 10.0)
    assert len(horizons) >= 2 and max(jumps) < 1e-12
    assert anchors[0] is None and anchors[-1] is not None and anchors[-1][0] > 20 and 0.0 < anchors[-1][1] < 1.0
    assert 0.95 * 600 < clock <= 600  # ended on its schedule, within 5% of the budget


def test_a_refitted_horizon_resumes_exactly(tmp_path, monkeypatch):
    """1 s a step in the 20-step warm-up, then 0.25 s, 30 s in all: the warm-up fit gives 30 steps
    and the refit at step 21 (70% of 30) moves the horizon to 62 with an anchor, which the
    checkpoints hold. A run stopped at step 40 and resumed from its checkpoint reaches the weights
    of the uninterrupted run: the resumed schedule goes on from the anchor too."""
    import symnet.train as train_mod
    from symnet.train import Hook

    clock = [0.0]
    monkeypatch.setattr(train_mod.time, "monotonic", lambda: clock[0])

    class Tick(Hook):
        def after_step(self, state) -> None:
            clock[0] += 1.0 if state.step < 20 else 0.25

    class StopAt40(Hook):
        def after_step(self, state) -> None:
            if state.step == 40:
                state.stop = "test stop at 40"

    cfg = replace(tiny_config(1000, max_minutes=0.5, schedule_span="minutes", ckpt_every=1000),
                  optim={"warmup_steps": 20})
    ref = fit(tiny_data(8), cfg, tmp_path / "ref", hooks=[Tick()])
    a = read_checkpoint(tmp_path / "ref" / "checkpoints" / "last.pt")
    assert not ref.stopped_on_time and ref.step == a["config"]["train"]["max_steps"] == 62
    assert a["schedule_anchor"][0] == 21 and 0.0 < a["schedule_anchor"][1] < 1.0
    assert a["optimizer"]["param_groups"][0]["lr"] == pytest.approx(0.0, abs=1e-12)
    clock[0] = 0.0
    fit(tiny_data(8), cfg, tmp_path / "cut", hooks=[Tick(), StopAt40()])
    assert read_checkpoint(tmp_path / "cut" / "checkpoints" / "last.pt")["step"] == 40
    fit(tiny_data(8), cfg, tmp_path / "cut", resume=True, hooks=[Tick()])
    b = read_checkpoint(tmp_path / "cut" / "checkpoints" / "last.pt")
    assert b["step"] == ref.step and b["schedule_anchor"] == a["schedule_anchor"]
    _assert_same_weights(a["model"], b["model"])


def test_schedule_span_minutes_refits_down_when_the_steps_slow_down(monkeypatch):
    # 1 s per step, then 2 s from step 30: without a refit the time stops the run at ~60% of its
    # cosine (LR still high); with them the horizon comes down and the run ends on it
    def slow_down(step):
        return 1.0 if step < 30 else 2.0

    total, clock, _ = _drive_schedule_hook(monkeypatch, slow_down, 10.0, refit_fractions=())
    assert clock > 600 and total == 582  # stopped by the time budget, far from the horizon
    total, clock, horizons = _drive_schedule_hook(monkeypatch, slow_down, 10.0)
    assert horizons[0] == 582 and horizons[-1] < 582 and clock <= 600


def test_schedule_span_minutes_keeps_the_horizon_of_a_steady_clock(monkeypatch):
    # refits within refit_tolerance change nothing: a steady machine gets the first fit's schedule
    total, clock, horizons = _drive_schedule_hook(monkeypatch, lambda s: 1.0, 10.0)
    assert horizons == [582] and total == 582 and clock == pytest.approx(582.0)


def test_schedule_span_steps_keeps_max_steps_when_time_stops_the_run(tmp_path, one_second_per_step):
    res = fit(tiny_data(8), tiny_config(1000, max_minutes=1.0, ckpt_every=1000), tmp_path, hooks=[one_second_per_step])
    assert res.stopped_on_time and res.step == 62  # time read after the 61st tick exceeds 60 s
    assert read_checkpoint(tmp_path / "checkpoints" / "last.pt")["config"]["train"]["max_steps"] == 1000


def test_resume_keeps_a_fitted_horizon_unless_max_steps_is_asked():
    from symnet.train import resume_request

    stored = tiny_config(59, max_minutes=1.0, schedule_span="minutes")  # 59: fitted by the first run
    asked_file = tiny_config(1000, max_minutes=1.0, schedule_span="minutes")  # the config file again
    assert resume_request(stored, asked_file, None, None, None, "run").train.max_steps == 59
    assert resume_request(stored, None, None, None, None, "run").train.max_steps == 59
    assert resume_request(stored, asked_file, None, None, 80, "run").train.max_steps == 80
    assert resume_request(stored, asked_file, ["train.max_steps=90"], None, None, "run").train.max_steps == 90
    steps_run = tiny_config(59)  # schedule_span=steps: the asked max_steps extends the run as before
    assert resume_request(steps_run, tiny_config(1000), None, None, None, "run").train.max_steps == 1000


def test_cpr_xyz_run_holds_the_code_centres_of_its_tables(tmp_path):
    from types import SimpleNamespace

    from symnet.data import code_prefix_centres

    rng = np.random.default_rng(2)
    verts = rng.uniform(-40, 40, (300, 3)).astype(np.float32)
    table = SimpleNamespace(vertices=verts, main_vertices=verts, bits=8, obj_id=1,
                            codes=rng.integers(0, 256, 300).astype(np.uint32))
    data = tiny_data(8)
    cfg = replace(tiny_config(4), model={"cpr_xyz": True})
    with pytest.raises(ValueError, match=r"model.cpr_xyz needs the code tables of the training data"):
        fit(data, cfg, tmp_path / "no_tables")
    data.dataset.tables = {1: table}
    fit(data, cfg, tmp_path / "run")
    want = torch.from_numpy(code_prefix_centres(table, 8))[None]
    assert torch.equal(read_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")["model"]["code_centres"], want)
    model, _ = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")
    assert torch.equal(model.code_centres, want)


def test_cpr_lr_scale_gives_cpr_its_own_learning_rate_through_the_schedule():
    """optim.cpr_lr_scale: CPR's parameters form their own group at lr * scale, every other
    parameter keeps lr, each parameter is in exactly one group, and the schedule scales both."""
    from symnet.model import build_model
    from symnet.train import _optimizer, lr_lambda_factory

    cfg = replace(tiny_config(1), optim={"lr": 2e-3, "cpr_lr_scale": 3.0, "warmup_steps": 0})
    model = build_model(cfg.model, [1])
    opt = _optimizer(cfg, model)
    groups = opt.param_groups
    assert [g["lr"] for g in groups] == pytest.approx([2e-3, 6e-3])
    assert {id(p) for p in groups[1]["params"]} == {id(p) for p in model.cpr.parameters()}
    ids = [id(p) for g in groups for p in g["params"]]
    assert sorted(ids) == sorted(id(p) for p in model.parameters())
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda_factory(0, 10, "cosine"))
    for _ in range(5):
        opt.step()
        sched.step()
    assert groups[1]["lr"] == pytest.approx(3.0 * groups[0]["lr"]) and groups[0]["lr"] < 2e-3
    assert len(_optimizer(replace(cfg, optim={"cpr_lr_scale": 1.0}), model).param_groups) == 1


@pytest.mark.parametrize("kwargs, message", [
    # set after the config's check: max_steps 0 and seed -1 went through, 2.5 was cut to 2
    ({"max_steps": 0}, r"train: train.max_steps must be a finite number > 0, got 0"),
    ({"seed": -1}, r"train: train.seed must be a finite number >= 0, got -1"),
    ({"max_steps": 2.5}, r"train: max_steps must be an integer, got 2.5"),
    ({"seed": True}, r"train: seed must be an integer, got True"),
])
def test_train_checks_its_seed_and_max_steps_before_any_work(tmp_path, kwargs, message):
    with pytest.raises(ValueError, match=message):
        train(tmp_path / "no_dataset", out_dir=tmp_path / "run", **kwargs)
    assert not (tmp_path / "run").exists()
