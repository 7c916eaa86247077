"""Subprocess entry for the train tests: trains a tiny SymNet on analytic crops.

usage: python _train_script.py OUT_DIR STEPS [--resume] [--delay S] [--dump-rank-weights]
[--kill-after-step N] [--val-every N] (under torchrun for DDP). One thread per process, so runs are
bit-reproducible. ``--kill-after-step N``: the process SIGKILLs itself once step N is done and
every hook has seen it -- a kill at a known instant instead of a timed one. ``--val-every N``:
validation on six of the training crops every N steps.
"""

from __future__ import annotations

import sys
from pathlib import Path
from types import SimpleNamespace

sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch  # noqa: E402
from _synth_crops import BoxObject, SynthCrops  # noqa: E402

from symnet.config import Config, config_from_dict  # noqa: E402
from symnet.train import Hook, fit  # noqa: E402

TINY_MODEL = dict(backbone="resnet18", backbone_layers=3, input_size=64, output_size=32, bits=8,
                  decoder_channels=32, cpr_channels=32, cpr_fc=64, channels_last=False)


def tiny_config(steps: int, **train) -> Config:
    return config_from_dict({"model": TINY_MODEL,
                             "loss": {"pm_points": 128},
                             "optim": {"optimizer": "adam", "lr": 1e-3, "warmup_steps": 2},
                             "train": {"batch_size": 4, "max_steps": steps, "log_every": 2,
                                       "ckpt_every": 4, "device": "cpu", "seed": 3, **train}})


def tiny_data(n: int = 16, delay_s: float = 0.0):
    return SimpleNamespace(dataset=SynthCrops(n, seed=0, delay_s=delay_s), obj_ids=[1],
                           objects={1: BoxObject()}, code_dir=None, scheme="symcode", bits=8)


class KillAfterStep(Hook):
    def __init__(self, step: int):
        self.step = step

    def after_step(self, state) -> None:
        if state.step == self.step:
            import os
            import signal

            os.kill(os.getpid(), signal.SIGKILL)


def main() -> None:
    torch.set_num_threads(1)
    out, steps = Path(sys.argv[1]), int(sys.argv[2])
    delay = float(sys.argv[sys.argv.index("--delay") + 1]) if "--delay" in sys.argv else 0.0
    hooks = [KillAfterStep(int(sys.argv[sys.argv.index("--kill-after-step") + 1]))] \
        if "--kill-after-step" in sys.argv else []
    data = tiny_data(delay_s=delay)
    train, val = {}, None
    if "--val-every" in sys.argv:
        train = {"val_every": int(sys.argv[sys.argv.index("--val-every") + 1])}
        val = [data.dataset.samples[i] for i in range(6)]
    res = fit(data, tiny_config(steps, **train), out, resume="--resume" in sys.argv, hooks=hooks, val_crops=val)
    if "--dump-rank-weights" in sys.argv:
        import os

        rank = int(os.environ.get("RANK", "0"))
        torch.save(res.model.state_dict(), out / f"rank{rank}.pt")
    if torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()


if __name__ == "__main__":
    main()
