"""DDP under torchrun with 2 CPU processes (gloo): both ranks end with identical weights; rank 0 alone writes."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import torch

from train_helpers import H, W, light_cli_args

WORKER = textwrap.dedent("""
    import sys, torch
    torch.set_num_threads(1)
    from selfcal_ros.cli import build_parser
    from selfcal_ros.train.ddp import init_distributed, shutdown
    from selfcal_ros.train.loop import Trainer
    from selfcal_ros.train.setup import build

    args = build_parser().parse_args(sys.argv[1:])
    ctx = init_distributed(args.device)
    model, dataset, cfg, resume, out = build(args, ctx)
    trainer = Trainer(model, dataset, cfg, ctx, out, resume)
    initial = {k: v.clone() for k, v in model.state_dict().items()}
    trainer.fit()
    torch.save({"initial": initial, "final": model.state_dict(), "world": ctx.world_size},
               out / f"rank{ctx.rank}.pt")
    shutdown(ctx)
""")


def test_two_gloo_ranks_keep_identical_weights(tmp_path):
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(script),
           "train", "--motions", "turns", "--seeds", "0", "--frames", "10", "--width", str(W), "--height", str(H),
           "--batch", "2", "--steps", "3", "--device", "cpu", "--no-progress", "--out", str(out), *light_cli_args()]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    s0 = torch.load(out / "rank0.pt", weights_only=True)
    s1 = torch.load(out / "rank1.pt", weights_only=True)
    assert s0["world"] == s1["world"] == 2
    for k in s0["final"]:
        assert torch.equal(s0["final"][k], s1["final"][k]), f"ranks differ in {k}"
    # Training happened (weights moved), so the equality above is not the trivial one of two untouched copies.
    moved = [k for k in s0["final"] if s0["final"][k].is_floating_point()
             and not torch.equal(s0["final"][k], s0["initial"][k])]
    assert len(moved) > 10
    # Rank 0 alone wrote the outputs: one model, one checkpoint for the final step.
    assert (out / "model.pt").is_file()
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["step_0000003.pt"]
