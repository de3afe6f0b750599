#!/usr/bin/env python
"""Benchmark: `gwdata train` throughput per stage on the CPU at the tiny config, and the paper config's memory per
GPU worked out from parameter, gradient, optimizer and activation sizes.

Throughput rows, all in one run over the same converted synthetic mix (tests' ``tiny_mix``, 112x56 clips, 4 + 4
frames; stage 1 on the 10:10:1:1 mix, the other stages on its OpenScene source), each in a fresh subprocess:

- ``compute floor``: the same model, optimizer and loss on one batch held in memory (forward, backward, AdamW),
  no loader: what the step costs without data;
- ``loader floor``: the stage's MixDataset alone through ``dataloader(num_workers=k)``: what the data costs;
- ``train (k workers)``: ``gwdata.train.trainer.train`` for ``--steps`` steps (first 2 dropped as warm-up), with
  the clips/s and ``data_wait`` it logs, and the process's peak RSS (and its workers' largest).

The trainer's clips/s is reported as a fraction of the compute floor measured in the same run (the machine is
shared and noisy: only same-run ratios mean anything).

The memory section builds the paper model on the meta device (exact parameter counts, no memory) and measures the
bytes autograd saves for backward with ``torch.autograd.graph.saved_tensors_hooks`` under bf16 autocast on the
CPU for one transformer block at the paper width on one frame's tokens and one DPT head on one 518x294 frame;
these are scaled by the stage's token and frame counts (see ``paper_memory``). It is an estimate on paper, not a
GPU measurement.

    python bench/bench_train.py                 # builds the tiny mix in a temp dir
    python bench/bench_train.py --steps 12 --memory-only
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

STAGES = ("1", "2-world", "2-plan", "3")
GiB = 1024 ** 3


def commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parents[1]).stdout.strip() or "?"
    except OSError:
        return "?"


def _stage_data(tm: dict, stage: str) -> str:
    return tm["mix"] if stage == "1" else tm["openscene"]


# ----------------------------------------------------------------------------------------------------------------
# one measurement per subprocess (peak RSS is per process)


def _child(args) -> dict:
    import torch

    torch.set_num_threads(args.threads)
    tm = json.loads(args.tiny)
    stage, kind = args.stage, args.kind
    from gwmodel.train.command import resolve_config

    cfg = resolve_config("tiny", stage, steps=args.steps, batch_size=args.batch_size)
    data = _stage_data(tm, stage)
    out = {"stage": stage, "kind": kind, "workers": args.workers}
    if kind == "train":
        from gwmodel.train.trainer import TrainSpec, train

        run = Path(args.tmp) / f"run-{stage}-{args.workers}"
        recs = []
        spec = TrainSpec(data=data, stage=stage, cfg=cfg, out=run, workers=args.workers, progress=False,
                         hooks={"step": recs.append})
        code = train(spec, echo=lambda *a, **k: None)
        assert code == 0, code
        body = recs[2:]
        out["clips_per_s"] = statistics.median(r["clips_per_s"] for r in body)
        out["data_wait"] = statistics.mean(r["data_wait"] for r in body)
    elif kind == "compute":
        import gwmodel
        from gwdata.mix import MixDataset
        from gwmodel.losses import compute_losses
        from gwmodel.score_targets import score_targets
        from gwmodel.train.data import resolve_data
        from gwmodel.train.optim import build_optimizer

        d = resolve_data(data, stage, Path(args.tmp) / f"compute-{stage}", write=True)
        batch = MixDataset(d.mix_path, batch_size=cfg.train.batch_size).batch_at(0)
        torch.manual_seed(0)
        model = gwmodel.build_model(cfg).train()
        opt, sched = build_optimizer(model, cfg, stage)
        times = []
        for _ in range(args.steps):
            t0 = time.perf_counter()
            res_out = model(batch, stage)
            st = None
            if stage in ("2-plan", "3"):
                st = torch.as_tensor(score_targets(res_out["trajectory"].detach(), batch)["score"],
                                     dtype=torch.float32)
            compute_losses(res_out, batch, cfg, stage, score_targets=st).total.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            opt.zero_grad(set_to_none=True)
            sched.step()
            times.append(time.perf_counter() - t0)
        out["clips_per_s"] = cfg.train.batch_size / statistics.median(times[2:])
    else:  # loader
        from gwdata.mix import MixDataset
        from gwmodel.train.data import resolve_data

        d = resolve_data(data, stage, Path(args.tmp) / f"loader-{stage}", write=True)
        ds = MixDataset(d.mix_path, batch_size=cfg.train.batch_size)
        n, t0 = 0, None
        for epoch in range(4):
            ds.set_epoch(epoch)
            for i, b in enumerate(ds.dataloader(num_workers=args.workers)):
                if t0 is None:
                    t0 = time.perf_counter()  # after the first batch: worker start-up is not the steady rate
                    continue
                n += len(b["meta"])
        out["clips_per_s"] = n / (time.perf_counter() - t0)
    out["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out["workers_peak_rss_mib"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return out


def _measure(tm: dict, tmp: str, stage: str, kind: str, workers: int, steps: int, batch_size: int) -> dict:
    cmd = [sys.executable, __file__, "--child", "--tiny", json.dumps(tm), "--tmp", tmp, "--stage", stage,
           "--kind", kind, "--workers", str(workers), "--steps", str(steps), "--batch-size", str(batch_size)]
    r = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"))
    if r.returncode != 0:
        raise SystemExit(f"child failed: {' '.join(cmd[-10:])}\n{r.stderr[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def throughput(args) -> list:
    from gwdata.synth import World
    from tests.conftest import build_tiny_mix

    tmp = tempfile.mkdtemp(prefix="bench_train_")
    t = build_tiny_mix(Path(tmp) / "data", World(seed=0, duration_s=40.0))
    tm = {"mix": str(t.mix), "openscene": str(t.datasets["openscene"])}
    rows = []
    for stage in args.stages:
        row = {"stage": stage}
        row["compute"] = _measure(tm, tmp, stage, "compute", 0, args.steps, args.batch_size)
        for w in args.workers:
            row[f"loader{w}"] = _measure(tm, tmp, stage, "loader", w, args.steps, args.batch_size)
            row[f"train{w}"] = _measure(tm, tmp, stage, "train", w, args.steps, args.batch_size)
        rows.append(row)
        print(json.dumps(row), file=sys.stderr)
    return rows


# ----------------------------------------------------------------------------------------------------------------
# the paper config's memory per GPU


def _saved_bytes(fn) -> int:
    """Bytes of the tensors autograd saves for backward while ``fn()`` runs (each storage counted once)."""
    import torch

    seen = {}

    def pack(t):
        try:
            key = (t.untyped_storage().data_ptr(), t.dtype)
            seen[key] = max(seen.get(key, 0), t.untyped_storage().nbytes())
        except (RuntimeError, NotImplementedError):
            pass
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        fn()
    return sum(seen.values())


def paper_memory(batch_per_gpu: int = 2, gpus: int = 32) -> dict:
    """Memory per GPU of the paper config at ``batch_per_gpu`` clips (bf16 autocast, fp32 master weights).

    - weights fp32 4 B and DDP's gradient buckets 4 B (a copy of the gradients: ``gradient_as_bucket_view`` is
      off) for every parameter, gradients fp32 4 B and AdamW exp_avg + exp_avg_sq 8 B for the modules the stage
      trains: 20 B per trained parameter (no ZeRO sharding, so independent of the GPU count, which only sets the
      global batch);
    - activations kept for backward: per transformer block and token, measured on one block at the paper width
      (bf16 autocast, one frame's 777 patch + 5 special tokens, memory-efficient attention assumed on the GPU:
      linear in tokens); x 24 frame + 24 global aggregator blocks per input frame; plus the DPT depth and point
      heads per frame (measured in fp32 on one 518x294 frame: ``heads.fp32`` runs them with autocast off), plus
      the depth head once per future chunk in the world stages. The camera head, world model and planner work on
      few tokens (S, K*M = 256, R*T_p = 512) and are left out;
    - the DINOv2 patch embed (24 ViT-L blocks) under the default ``train.freeze`` rule: with ``--pretrained``
      (the paper's recipe; stages 2 and 3 inherit it) it is frozen, so it keeps no activations, gradients or
      AdamW moments; from scratch it trains under ``backbone.patch_embed_checkpointing``, keeping each block's
      bf16 input plus one block's recomputed activations for the whole batch during backward;
    - not counted: the CUDA context and allocator fragmentation (typically 1-3 GiB), temporaries of the forward
      that are freed before backward.
    """
    import torch

    import gwmodel
    from gwmodel.model.dpt_head import DPTHead
    from gwmodel.model.layers import Block, RotaryPositionEmbedding2D, patch_positions

    torch.set_num_threads(max(1, torch.get_num_threads()))
    cfg = gwmodel.preset("paper")
    with torch.device("meta"):
        model = gwmodel.build_model(cfg)
    counts = {}
    for name, mod in model.named_children():
        counts[name] = sum(p.numel() for p in mod.parameters())
    n_params = sum(counts.values())

    b = cfg.backbone
    H, W = 294, 518
    hp, wp = H // b.patch_size, W // b.patch_size
    n_special = 1 + b.num_register_tokens
    tokens = hp * wp + n_special
    C = cfg.token_width
    block = Block(C, b.num_heads, b.mlp_ratio, init_values=b.init_values, qk_norm=b.qk_norm,
                  rope=RotaryPositionEmbedding2D(b.rope_freq))
    x = torch.randn(1, tokens, C, requires_grad=True)
    pos = patch_positions(1, hp, wp, n_special, "cpu")
    with torch.autocast("cpu", dtype=torch.bfloat16):
        per_block = _saved_bytes(lambda: block(x, pos=pos))
    h = cfg.heads
    head = DPTHead(2 * C, patch_size=b.patch_size, output_dim=2, features=h.dpt_features,
                   out_channels=h.dpt_out_channels, intermediate_layer_idx=list(range(4)), down_ratio=h.dpt_down_ratio)
    feats = [torch.randn(1, 1, hp * wp, 2 * C, requires_grad=True) for _ in range(4)]
    # measured in fp32 and halved: bf16 convolutions on the CPU are far too slow to run at this size, and under
    # CUDA autocast the convolutions' saved inputs are bf16
    per_head_frame = _saved_bytes(lambda: head(feats, (H, W)))  # fp32: heads.fp32
    blocks_per_frame = 2 * b.depth
    vit_blocks = 24 if b.patch_embed == "dinov2_vitl14_reg" else 0
    frozen = sum(p.numel() for n, p in model.named_parameters()
                 if n.startswith(("aggregator.patch_embed.", "aggregator.camera_token", "aggregator.register_token")))
    block_input = tokens * C * 2  # one bf16 block input (what a checkpointed block keeps)
    used = {"1": ("aggregator", "camera_head", "depth_head", "point_head"),
            "2-world": ("aggregator", "camera_head", "depth_head", "point_head", "ego_encoder", "world_model"),
            "2-plan": ("aggregator", "camera_head", "depth_head", "point_head", "ego_encoder", "action_model"),
            "3": tuple(counts)}
    stages = {}
    for stage, frames, fut in (("1", 8, 0), ("2-world", 4, 4), ("2-plan", 4, 0), ("3", 4, 4)):
        # every weight (4 B) and DDP bucket slot (4 B) exists; gradients and AdamW moments (12 B) only for the
        # modules the stage trains (the others get no gradient, so AdamW keeps no state for them)
        trained = sum(counts[m] for m in used[stage])
        n_frames = batch_per_gpu * frames
        heads = batch_per_gpu * (frames * 2 * per_head_frame + fut * per_head_frame)
        blocks = n_frames * blocks_per_frame * per_block
        # aggregator checkpointing: each block keeps its bf16 input, plus one block recomputed at a time
        blocks_ckpt = n_frames * (blocks_per_frame * block_input + per_block)
        # a training DINOv2 under patch_embed_checkpointing: the same rule over its 24 blocks
        vit_ckpt = n_frames * (vit_blocks * block_input + per_block) if vit_blocks else 0
        pre_static = 8 * n_params + 12 * (trained - frozen)
        scratch_static = 8 * n_params + 12 * trained
        stages[stage] = {"frames": frames, "static_gib": pre_static / GiB, "activations_gib": (blocks + heads) / GiB,
                         "total_gib": (pre_static + blocks + heads) / GiB,
                         "with_block_checkpointing_gib": (pre_static + blocks_ckpt + heads) / GiB,
                         "scratch_total_gib": (scratch_static + blocks + vit_ckpt + heads) / GiB,
                         "scratch_with_block_checkpointing_gib": (scratch_static + blocks_ckpt + vit_ckpt + heads)
                         / GiB}
    return {"params": n_params, "params_by_module": counts,
            "per_block_token_bytes": per_block / tokens, "per_block_frame_mib": per_block / 2 ** 20,
            "per_dpt_head_frame_mib": per_head_frame / 2 ** 20, "blocks_per_frame": blocks_per_frame,
            "frozen_params": frozen,
            "tokens_per_frame": tokens, "batch_per_gpu": batch_per_gpu, "gpus": gpus,
            "global_batch": batch_per_gpu * gpus, "stages": stages}


# ----------------------------------------------------------------------------------------------------------------


def report(rows, mem, args) -> str:
    lines = [f"commit {commit()}, {os.cpu_count()} CPUs, torch {__import__('torch').__version__}, "
             f"1 intra-op thread, batch {args.batch_size}, {args.steps} steps (2 warm-up dropped)", ""]
    if rows:
        ws = args.workers
        head = "| stage | compute floor clips/s | " + " | ".join(
            f"loader {w}w clips/s | train {w}w clips/s | x floor | data_wait | peak RSS MiB (workers)" for w in ws)
        lines += [head + " |", "|" + "---|" * (2 + 5 * len(ws))]
        for r in rows:
            cf = r["compute"]["clips_per_s"]
            cells = [r["stage"], f"{cf:.2f}"]
            for w in ws:
                tr, ld = r[f"train{w}"], r[f"loader{w}"]
                cells += [f"{ld['clips_per_s']:.1f}", f"{tr['clips_per_s']:.2f}", f"{tr['clips_per_s'] / cf:.2f}",
                          f"{tr['data_wait']:.3f}",
                          f"{tr['peak_rss_mib']:.0f} ({tr['workers_peak_rss_mib']:.0f})"]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    if mem:
        lines += [f"paper config: {mem['params'] / 1e9:.3f} B parameters "
                  f"({', '.join(f'{k} {v / 1e6:.1f}M' for k, v in mem['params_by_module'].items())}); "
                  "weights and DDP buckets 8 B per parameter, gradients and AdamW moments 12 B per trained one",
                  f"activations saved for backward (bf16 autocast, measured on CPU per component): "
                  f"{mem['per_block_frame_mib']:.1f} MiB per transformer block per frame "
                  f"({mem['per_block_token_bytes']:.0f} B/token, {mem['tokens_per_frame']} tokens), "
                  f"{mem['blocks_per_frame']} aggregator blocks per frame; {mem['per_dpt_head_frame_mib']:.0f} MiB "
                  f"per DPT head per 518x294 frame (fp32); {mem['frozen_params'] / 1e6:.1f}M parameters frozen "
                  "with --pretrained",
                  "",
                  f"| stage | frames | weights, grads, AdamW, buckets GiB | activations GiB (batch "
                  f"{mem['batch_per_gpu']}) | total GiB per GPU | with backbone.grad_checkpointing | from scratch "
                  "(DINOv2 trains, checkpointed) | from scratch with backbone.grad_checkpointing |",
                  "|---|---|---|---|---|---|---|---|"]
        for s, v in mem["stages"].items():
            lines.append(f"| {s} | {v['frames']} | {v['static_gib']:.1f} | {v['activations_gib']:.1f} | "
                         f"{v['total_gib']:.1f} | {v['with_block_checkpointing_gib']:.1f} | "
                         f"{v['scratch_total_gib']:.1f} | {v['scratch_with_block_checkpointing_gib']:.1f} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    ap.add_argument("--stages", nargs="+", default=list(STAGES))
    ap.add_argument("--memory-only", action="store_true")
    ap.add_argument("--no-memory", action="store_true")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--tiny", help=argparse.SUPPRESS)
    ap.add_argument("--tmp", help=argparse.SUPPRESS)
    ap.add_argument("--stage", help=argparse.SUPPRESS)
    ap.add_argument("--kind", help=argparse.SUPPRESS)
    ap.add_argument("--threads", type=int, default=1, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        args.workers = args.workers[0] if isinstance(args.workers, list) else args.workers
        print(json.dumps(_child(args)))
        return
    rows = [] if args.memory_only else throughput(args)
    mem = None if args.no_memory else paper_memory()
    print(report(rows, mem, args))


if __name__ == "__main__":
    main()
