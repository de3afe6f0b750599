#!/usr/bin/env python
"""Benchmark: GeoWorldAD model cost on the CPU, each figure against a baseline measured in the same run.

Sections (``--only`` picks some):

- ``params``: parameter count of every preset (built on the meta device; nothing is allocated).
- ``step``: forward + backward of the ``tiny`` aggregator on 8 frames, batch 2, at 224x126 and 518x294,
  against a plain ``torch.nn.TransformerEncoder`` stack of the same width, the same number of attention
  blocks (2 x depth: frame + global) and the same token count (all 8 frames' tokens in one sequence, full
  attention). The heads (camera + depth + points; world model + planner) are timed separately on detached
  aggregator outputs. Rows are interleaved (stack, aggregator, heads, stack, ...) so that load from other users
  hits all alike; the table gives medians and the ratio of medians. Peak memory: the peak resident set of a
  fresh subprocess per row above its peak before the first step, i.e. with model and inputs built (CPU; there
  is no allocator counter).
- ``stream``: ``tiny`` inference (no grad) at 224x126: the cost of adding frame n to a stream (KV cache of
  n - 1 frames) against re-running the causal batch forward on all n frames, n = 4, 8, 16.

    python bench/bench_model.py                    # everything (the 518x294 rows take minutes on 2 cores)
    python bench/bench_model.py --only params stream --repeat 5
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

import gwmodel  # noqa: E402


def _images(B, S, H, W, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (B, S, H, W, 3), dtype=torch.uint8, generator=g)


def _batch(B, S, H, W, n_obs):
    return {"images": _images(B, S, H, W), "ego_status": torch.randn(B, 10),
            "ego_status_valid": torch.ones(B, 10, dtype=torch.bool), "meta": [{"n_obs": n_obs}] * B}


def params_table():
    rows = []
    for name in ("tiny", "small", "paper"):
        with torch.device("meta"):
            m = gwmodel.build_model(gwmodel.preset(name))
        groups = {}
        for n, p in m.named_parameters():
            groups[n.split(".")[0]] = groups.get(n.split(".")[0], 0) + p.numel()
        rows.append((name, sum(groups.values()), groups))
    return rows


# ------------------------------------------------------------------------------------------------------------
# one measurement per subprocess: "kind H W" -> JSON {seconds: [...], peak_mib}


def _measure(kind: str, H: int, W: int, repeat: int, threads: int) -> dict:
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    cfg = gwmodel.preset("tiny")
    B, S = 2, 8
    model = gwmodel.build_model(cfg).train()
    C = cfg.backbone.embed_dim
    x = model._images(_images(B, S, H, W), cfg.backbone.patch_size)
    P = (H // 14) * (W // 14) + 1 + cfg.backbone.num_register_tokens
    if kind == "stack":
        layer = torch.nn.TransformerEncoderLayer(C, cfg.backbone.num_heads, int(C * cfg.backbone.mlp_ratio),
                                                 dropout=0.0, batch_first=True, norm_first=True,
                                                 activation="gelu")
        net = torch.nn.TransformerEncoder(layer, 2 * cfg.backbone.depth, enable_nested_tensor=False)
        tokens = torch.randn(B, S * P, C)

        def step():
            net(tokens).sum().backward()
    elif kind == "aggregator":
        def step():
            layers, _ = model.aggregator(x)
            sum(t.sum() for t in layers if t is not None).backward()
    elif kind in ("heads", "world_plan"):
        with torch.no_grad():
            layers, psi = model.aggregator(x)
        layers = [None if t is None else t.clone().requires_grad_() for t in layers]
        status = torch.randn(B, 10)

        def step():
            if kind == "heads":
                out = model._geometry_heads(layers, psi, (H, W))
                loss = sum(p.sum() for p in model.camera_head(layers)) + sum(v.sum() for v in out.values())
            else:
                ego = model.ego_encoder(status, torch.ones(B, 10, dtype=torch.bool))
                fut = model._future(layers, psi, (H, W), ego)
                plan = model._plan(layers, ego, fut["q_fut"])
                loss = fut["future_depth"].sum() + plan["trajectory"].sum() + plan["scores"].sum()
            loss.backward()
    else:
        raise ValueError(kind)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # model and inputs built, nothing run yet
    step()  # warm-up (kernels, caches)
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        step()
        times.append(time.perf_counter() - t)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"seconds": times, "peak_mib": max(0, peak - rss0) / 1024}


def _run_sub(kind, H, W, repeat, threads):
    out = subprocess.run([sys.executable, __file__, "--_measure", kind, str(H), str(W), str(repeat), str(threads)],
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def step_table(repeat: int, threads: int, sizes):
    kinds = ("stack", "aggregator", "heads", "world_plan")
    rows = []
    for H, W in sizes:
        res = {k: {"seconds": [], "peak_mib": 0.0} for k in kinds}
        for _ in range(repeat):  # interleaved rounds, one timed step per fresh process and round
            for k in kinds:
                r = _run_sub(k, H, W, 1, threads)
                res[k]["seconds"] += r["seconds"]
                res[k]["peak_mib"] = max(res[k]["peak_mib"], r["peak_mib"])
        rows.append(((H, W), res))
    return rows


def stream_table(repeat: int, threads: int, frames=(4, 8, 16), H=126, W=224):
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = gwmodel.build_model(gwmodel.preset("tiny")).eval()
    imgs = _images(1, max(frames), H, W)
    rows = []
    with torch.no_grad():
        for n in frames:
            batch = {"images": imgs[:, :n], "meta": [{"n_obs": n}]}
            state = model.init_stream()
            for t in range(n - 1):
                _, state = model.stream(imgs[:, t:t + 1], state)
            st, bt = [], []
            for _ in range(repeat):
                s = _copy_state(state)
                t0 = time.perf_counter()
                model.stream(imgs[:, n - 1:n], s)
                st.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                model(batch, "1")
                bt.append(time.perf_counter() - t0)
            rows.append((n, statistics.median(st), statistics.median(bt)))
    return rows


def _copy_state(state):
    import copy

    return copy.copy(state)  # stream() rebinds the cache lists, it never mutates them in place


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", nargs="*", choices=["params", "step", "stream"], default=None)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--sizes", nargs="*", default=["224x126", "518x294"], help="WxH of the step rows")
    ap.add_argument("--_measure", nargs=5, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a._measure:
        kind, H, W, repeat, threads = a._measure
        print(json.dumps(_measure(kind, int(H), int(W), int(repeat), int(threads))))
        return
    only = set(a.only or ["params", "step", "stream"])
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    print(f"commit {commit}, torch {torch.__version__}, {platform.processor() or platform.machine()}, "
          f"{a.threads} threads, repeat {a.repeat}")
    if "params" in only:
        print("\n| preset | parameters | aggregator | camera/depth/point heads | world model | planner + ego MLP |")
        print("|---|---|---|---|---|---|")
        for name, total, g in params_table():
            heads = g.get("camera_head", 0) + g.get("depth_head", 0) + g.get("point_head", 0)
            plan = g.get("action_model", 0) + g.get("ego_encoder", 0)
            print(f"| {name} | {total / 1e6:.2f} M | {g['aggregator'] / 1e6:.2f} M | {heads / 1e6:.2f} M | "
                  f"{g.get('world_model', 0) / 1e6:.2f} M | {plan / 1e6:.2f} M |")
    if "step" in only:
        sizes = [tuple(int(v) for v in s.split("x"))[::-1] for s in a.sizes]
        print("\n| input (W x H), 8 frames, batch 2 | TransformerEncoder stack | aggregator | ratio | "
              "camera+depth+point heads | world model + planner | peak MiB (stack / aggregator / heads / "
              "world+plan) |")
        print("|---|---|---|---|---|---|---|")
        for (H, W), res in step_table(a.repeat, a.threads, sizes):
            med = {k: statistics.median(v["seconds"]) for k, v in res.items()}
            print(f"| {W} x {H} | {med['stack']:.3f} s | {med['aggregator']:.3f} s | "
                  f"{med['aggregator'] / med['stack']:.2f} | {med['heads']:.3f} s | {med['world_plan']:.3f} s | "
                  + " / ".join(f"{res[k]['peak_mib']:.0f}" for k in res) + " |")
    if "stream" in only:
        print("\n| frames n | stream: add frame n | causal batch forward on n frames | ratio |")
        print("|---|---|---|---|")
        for n, s, b in stream_table(a.repeat, a.threads):
            print(f"| {n} | {s * 1e3:.1f} ms | {b * 1e3:.1f} ms | {b / s:.1f}x |")


if __name__ == "__main__":
    main()
