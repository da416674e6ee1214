"""DistributedDataParallel training for real: ``torchrun --nproc-per-node 2`` on the CPU (gloo)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import torch

from fovden.model import MultiScaleDenoiser, NetworkConfig
from fovden.train.synthetic import write_synthetic_sequence

DRIVER = textwrap.dedent("""
    import os, sys, torch
    from fovden.model import NetworkConfig
    from fovden.train.trainer import TrainConfig, train

    config = TrainConfig(data=sys.argv[1], out=sys.argv[2], steps=3, batch_size=1, crop=32, frames=3, lr=1e-2,
                         warmup_steps=1, ckpt_every=2, log_every=1, val_every=0, threads=1, device="cpu",
                         network=NetworkConfig(widths=(8, 12), convs_per_level=1))
    result = train(config, progress=False)
    torch.save({"state": result.model.state_dict(), "step": result.step, "world": os.environ["WORLD_SIZE"]},
               os.path.join(sys.argv[2], "rank%s.pt" % os.environ["RANK"]))
""")


def test_torchrun_two_processes_train_in_step(tmp_path):
    for i in range(2):
        write_synthetic_sequence(tmp_path / "data" / f"s{i}", 32, 32, frames=5, seed=i)
    driver = tmp_path / "driver.py"
    driver.write_text(DRIVER)
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           str(driver), str(tmp_path / "data"), str(run)]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    ckpt = torch.load(run / "checkpoint.pt", weights_only=False)
    assert ckpt["step"] == 3 and ckpt["meta"]["train_config"]["batch_size"] == 1
    ranks = [torch.load(run / f"rank{r}.pt") for r in (0, 1)]
    assert [(r["step"], r["world"]) for r in ranks] == [(3, "2"), (3, "2")]
    rank0, rank1 = (r["state"] for r in ranks)
    torch.manual_seed(0)
    init = MultiScaleDenoiser(NetworkConfig(widths=(8, 12), convs_per_level=1)).state_dict()
    changed = 0
    for name in rank0:
        assert torch.equal(rank0[name], rank1[name]), f"ranks disagree on {name}"
        assert torch.equal(rank0[name], ckpt["state_dict"][name]), name
        changed += int(not torch.equal(rank0[name], init[name]))
    assert changed == len(rank0)                     # every tensor was trained
    assert Path(run / "log.csv").read_text().count("\n") == 4   # header + 3 steps, rank 0 only
