"""The README's examples work (a doc test): every bash command block is extracted and

- every ``symnet CMD ...`` line (also under ``torchrun -m symnet.cli`` and ``./run.sh symnet``)
  is parsed by the CLI's own parser exactly as ``symnet`` would parse it (options, choices,
  types), and the configs and overrides of ``symnet train`` lines load;
- every input path the examples name (``--config``, ``--models``, the shared T-LESS data) and
  every repository path the README names in backticks or links exists;
- every ``./run.sh WORD`` is a command of ``run.sh``;
- the examples that run in seconds run: ``symnet synth`` (with tiny sizes), then
  ``symnet eval`` and ``symnet viz overlay`` exactly as written, on a results file of GT poses
  at the path the README's ``symnet predict`` writes.

A README example that breaks fails here.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from symnet import bop, cli
from symnet.config import load_config

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("SYMNET_SHARED", ROOT.parent / "shared"))
README = ROOT / "README.md"
TEXT = README.read_text()
# placeholders for the user's own data and outputs: never checked for existence
USER_PATH_PREFIXES = ("/data", "/shared", "out/", "runs/", "demo_out")


def bash_blocks(text: str) -> list[tuple[int, str]]:
    """``(first line number, body)`` of every fenced ```bash block."""
    out, lines, i = [], text.splitlines(), 0
    while i < len(lines):
        if lines[i].strip() == "```bash":
            start, body = i + 2, []
            i += 1
            while lines[i].strip() != "```":
                body.append(lines[i])
                i += 1
            out.append((start, "\n".join(body)))
        i += 1
    return out


def commands(text: str) -> list[tuple[int, list[str]]]:
    """``(README line, argv)`` of every command of every bash block: continuation lines joined,
    comments dropped."""
    out = []
    for start, body in bash_blocks(text):
        pending, first = "", None
        for k, line in enumerate(body.splitlines()):
            if first is None:
                first = start + k
            if line.rstrip().endswith("\\"):
                pending += line.rstrip()[:-1] + " "
                continue
            argv = shlex.split(pending + line, comments=True)
            if argv:
                out.append((first, argv))
            pending, first = "", None
    return out


def symnet_argv(argv: list[str]) -> list[str] | None:
    """The arguments after ``symnet`` (or ``-m symnet.cli``, ``./run.sh symnet``), else None."""
    if argv[0] == "symnet":
        return argv[1:]
    if argv[:2] == ["./run.sh", "symnet"]:
        return argv[2:]
    if "-m" in argv and argv[argv.index("-m") + 1] == "symnet.cli":
        return argv[argv.index("-m") + 2:]
    return None


COMMANDS = commands(TEXT)
SYMNET = [(n, a) for n, argv in COMMANDS if (a := symnet_argv(argv)) is not None]


def test_the_readme_has_examples_of_every_command():
    named = {a[0] for _, a in SYMNET}
    assert named == {"synth", "encode", "labels", "train", "predict", "eval", "viz", "demo"}
    assert len(SYMNET) >= 15
    # a command the extraction does not recognise would escape the checks below
    for n, argv in COMMANDS:
        assert argv[0] in ("symnet", "./run.sh", "torchrun"), f"README line {n}: {argv}"


@pytest.mark.parametrize("line,argv", SYMNET, ids=[f"line{n}" for n, _ in SYMNET])
def test_symnet_example_parses(line, argv, monkeypatch):
    """The CLI accepts the example as written; train examples' configs and overrides load."""
    monkeypatch.chdir(ROOT)  # the README's relative paths are relative to the repository
    try:
        args = cli.parse_args(argv)
    except SystemExit as e:
        pytest.fail(f"README line {line}: `symnet {shlex.join(argv)}` is rejected by the CLI (exit {e.code})")
    assert callable(args.func)
    if args.command == "train":
        load_config(args.config, args.overrides)
        if "/" in str(args.config):  # a path, not a shipped name: it must be where it says
            assert Path(args.config).is_file(), f"README line {line}: {args.config} does not exist"
    for value in vars(args).values():
        if isinstance(value, (str, Path)) and str(value).startswith("../shared/"):
            if not SHARED.is_dir():
                pytest.skip(f"shared data absent ({SHARED})")
            assert (ROOT / value).exists(), f"README line {line}: {value} does not exist"


def test_every_run_sh_example_is_a_run_sh_command():
    script = (ROOT / "run.sh").read_text()
    known = set(re.findall(r"^\s*([a-z]+)\)", script, flags=re.M))
    used = [(n, argv[1]) for n, argv in COMMANDS if argv[0] == "./run.sh"]
    assert used and {"demo", "test"} <= {w for _, w in used}
    for n, word in used:
        assert word in known, f"README line {n}: ./run.sh {word} is not a run.sh command ({sorted(known)})"


def test_repository_paths_named_in_the_readme_exist():
    """Backticked paths under configs/ docs/ src/ benchmarks/ tests/, Markdown links, and the
    shipped configs the README names."""
    named = set(re.findall(r"`((?:configs|docs|src|benchmarks|tests)/[\w./-]*)`", TEXT))
    named |= {p for p in re.findall(r"\]\(([^)#]+)\)", TEXT) if "://" not in p}
    named |= {p for _, argv in COMMANDS for p in argv if p.startswith("configs/")}
    assert {"configs/cpu_small.yaml", "configs/tless_pbr.yaml", "docs/interfaces.md"} <= named
    missing = sorted(p for p in named if not (ROOT / p).exists())
    assert not missing, f"README names paths that do not exist: {missing}"
    # the configs at the README's paths are the shipped ones (what `--config cpu_small` loads)
    for name in ("cpu_small", "tless_pbr"):
        assert load_config(f"configs/{name}.yaml") == load_config(name)


def test_console_script_runs():
    exe = Path(sys.executable).parent / "symnet"
    if not exe.is_file():
        pytest.skip(f"no console script next to {sys.executable}")
    r = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0
    for cmd in ("synth", "encode", "labels", "train", "predict", "eval", "viz", "demo"):
        assert cmd in r.stdout


def _example(cmd: str, *words: str) -> list[str]:
    """The first README example of ``symnet CMD`` (the words after CMD starting with ``words``)."""
    for _, a in SYMNET:
        if a[0] == cmd and list(a[1:1 + len(words)]) == list(words):
            return a
    raise AssertionError(f"the README has no `symnet {cmd} {' '.join(words)}` example")


def _shrunk(argv: list[str], **values: str) -> list[str]:
    """``argv`` with the values of the given options replaced (added when absent)."""
    argv = list(argv)
    for opt, v in values.items():
        opt = "--" + opt.replace("_", "-")
        if opt in argv:
            argv[argv.index(opt) + 1] = v
        else:
            argv += [opt, v]
    return argv


def test_examples_that_run_in_seconds_run(tmp_path, monkeypatch, capsys):
    """synth (tiny sizes), then eval and viz overlay exactly as the README writes them, on GT
    poses written where the README's predict example writes its results."""
    monkeypatch.chdir(tmp_path)
    synth = _shrunk(_example("synth"), train_images="1", test_images="2", width="96", height="72")
    assert cli.main(synth) == 0
    dataset = Path(synth[1])
    ev_argv = _example("eval")
    results = Path(ev_argv[1])
    predict = _example("predict")
    assert Path(predict[predict.index("--out") + 1]) == results  # eval reads what predict wrote
    assert Path(ev_argv[ev_argv.index("--dataset") + 1]) == dataset
    ds = bop.BopDataset(dataset)
    rows = []
    for scene_id in ds.scene_ids("test"):
        infos = ds.scene_gt_info("test", scene_id)
        for im_id, gts in ds.scene_gt("test", scene_id).items():  # the targets' GT poses
            rows += [bop.PoseEstimate(scene_id, im_id, g["obj_id"], 1.0, g["cam_R_m2c"], g["cam_t_m2c"], 0.1)
                     for g, info in zip(gts, infos[im_id]) if info["visib_fract"] >= 0.1]
    assert rows
    results.parent.mkdir(parents=True, exist_ok=True)
    bop.save_results_csv(results, rows)
    capsys.readouterr()
    assert cli.main(ev_argv) == 0
    out = capsys.readouterr().out
    assert "AR_MSSD 1.0000" in out and "AR_MSPD 1.0000" in out, out
    assert Path(ev_argv[ev_argv.index("--out") + 1]).is_file()
    overlay = _example("viz", "overlay")
    assert Path(overlay[2]) == results
    assert cli.main(overlay) == 0
    assert list(Path(overlay[overlay.index("--out") + 1]).glob("overlay_*.png"))
