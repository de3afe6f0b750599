#!/usr/bin/env python
"""GPU readiness check, for any CUDA machine: stage-1 training steps of the ``small`` and ``paper`` configs at
batch 2 under bf16 autocast, with the documented settings (heads in fp32, the paper recipe's frozen patch embed and
camera/register tokens, DINOv2 checkpointing when it trains), their step time and measured peak memory beside the
computed table of docs/benchmarks.md (``bench/bench_train.py``'s ``paper_memory``), and a 1-process ``torchrun``
with nccl that runs a DDP step.

Synthetic clips of 518x294 (8 frames, 2 clips per step, made by ``tests/modelbatch.py``): this measures the model,
not a loader. Prints a markdown table; ``--json`` writes the numbers.

    python bench/gpu_check.py                       # everything
    python bench/gpu_check.py --configs small --steps 4
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
GiB = 1024 ** 3


def _batch(device):
    import torch

    from tests.modelbatch import make_batch

    b = make_batch(2, hw=(294, 518), n_obs=4, n_fut=4)
    return {k: (v if k == "meta" or not isinstance(v, torch.Tensor) else v.to(device)) for k, v in b.items()}


def run_stage1(name: str, steps: int, sets=(), pretrained_recipe: bool = True) -> dict:
    """``steps`` stage-1 steps of preset ``name`` at batch 2; the first step is dropped from the timing."""
    import torch

    import gwmodel
    from gwmodel.config import apply_overrides
    from gwmodel.losses import compute_losses
    from gwmodel.train.freeze import freeze_parameters
    from gwmodel.train.optim import build_optimizer

    dev = torch.device("cuda")
    cfg = apply_overrides(gwmodel.preset(name), list(sets))
    torch.manual_seed(0)
    model = gwmodel.build_model(cfg)
    frozen = freeze_parameters(model) if (pretrained_recipe and cfg.backbone.patch_embed != "conv") else []
    model.to(dev).train()
    opt, sched = build_optimizer(model, cfg, "1")
    params = [p for p in model.parameters() if p.requires_grad]
    batch = _batch(dev)
    torch.cuda.reset_peak_memory_stats()
    times, losses = [], []
    for i in range(steps):
        torch.cuda.synchronize()
        t0 = time.perf_counter()
        with torch.autocast("cuda", dtype=torch.bfloat16):
            out = model(batch, "1")
        res = compute_losses(out, batch, cfg, "1")
        res.total.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.optim.grad_clip)
        opt.step()
        opt.zero_grad(set_to_none=True)
        sched.step()
        torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
        losses.append(float(res.total))
    return {"config": name, "sets": list(sets), "frozen_tensors": len(frozen),
            "step_s": sum(times[1:]) / max(1, len(times) - 1), "peak_gib": torch.cuda.max_memory_allocated() / GiB,
            "losses": losses, "depth_dtype": str(out["depth"].dtype)}


def ddp_child() -> None:
    """Run under torchrun: nccl process group, all_reduce, and one DDP step of the tiny model."""
    import torch
    import torch.distributed as dist

    import gwmodel
    from gwmodel.losses import compute_losses

    dist.init_process_group("nccl")
    rank = dist.get_rank()
    dev = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
    torch.cuda.set_device(dev)
    x = torch.ones(1, device=dev)
    dist.all_reduce(x)
    cfg = gwmodel.preset("tiny")
    model = torch.nn.parallel.DistributedDataParallel(gwmodel.build_model(cfg).to(dev), device_ids=[dev.index],
                                                      find_unused_parameters=True)
    from tests.modelbatch import make_batch

    b = make_batch(2, hw=(56, 112))
    b = {k: (v if k == "meta" or not isinstance(v, torch.Tensor) else v.to(dev)) for k, v in b.items()}
    with torch.autocast("cuda", dtype=torch.bfloat16):
        out = model(b, "1")
    compute_losses(out, b, cfg, "1").total.backward()
    dist.barrier()
    if rank == 0:
        print(json.dumps({"ddp_ok": True, "world_size": dist.get_world_size(), "all_reduce": float(x)}))
    dist.destroy_process_group()


def torchrun_check() -> dict:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "1", str(Path(__file__).resolve()),
           "--ddp-child"]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=600)
    last = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    return {"returncode": p.returncode, "result": json.loads(last[-1]) if last else None,
            "stderr_tail": p.stderr[-2000:] if p.returncode else ""}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", default="small,paper")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--ddp-child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.ddp_child:
        return ddp_child()
    import torch

    if not torch.cuda.is_available():
        raise SystemExit("gpu_check: no CUDA device (this check needs one)")
    from bench.bench_train import paper_memory

    computed = paper_memory()["stages"]["1"]
    rows = []
    for name in args.configs.split(","):
        variants = [()]
        if name == "paper":
            variants.append(("backbone.grad_checkpointing=true",))
        for sets in variants:
            try:
                rows.append(run_stage1(name, args.steps, sets))
            except torch.cuda.OutOfMemoryError as e:
                rows.append({"config": name, "sets": list(sets), "error": f"out of memory: {str(e)[:200]}"})
            torch.cuda.empty_cache()
    ddp = torchrun_check()
    print(f"device: {torch.cuda.get_device_name(0)}, {torch.cuda.get_device_properties(0).total_memory / GiB:.1f} "
          f"GiB; torch {torch.__version__}")
    print("| config | --set | step s | peak GiB (measured) | computed GiB (paper, docs/benchmarks.md) | losses |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        ref = "-"
        if r["config"] == "paper":
            ref = f"{computed['with_block_checkpointing_gib' if r['sets'] else 'total_gib']:.1f}"
        if "error" in r:
            print(f"| {r['config']} | {' '.join(r['sets'])} | - | {r['error']} | {ref} | - |")
        else:
            print(f"| {r['config']} | {' '.join(r['sets'])} | {r['step_s']:.3f} | {r['peak_gib']:.1f} | {ref} | "
                  f"{', '.join(f'{x:.3g}' for x in r['losses'])} |")
    print(f"torchrun 1 process, nccl: {'ok' if ddp['returncode'] == 0 and ddp['result'] else 'FAILED'} {ddp}")
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "ddp": ddp, "computed_stage1": computed}, indent=1))


if __name__ == "__main__":
    main()
